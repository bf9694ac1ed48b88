"""``pomona soup``: weight-space interpolation of two checkpoints."""

from __future__ import annotations

import pytest
import torch
from pomona.services.perception.infer import load_checkpoint
from pomona.services.perception.model import ModelConfig, build_model
from pomona.services.perception.soup import SoupError, interpolate_state_dicts, main, soup_model
from pomona.services.perception.train import TrainConfig, save_checkpoint


def _perturbed(cfg: ModelConfig, seed: int):
    torch.manual_seed(seed)
    m = build_model(cfg).eval()
    with torch.no_grad():
        for t in (*m.parameters(), *(b for b in m.buffers() if b.is_floating_point())):
            t.add_(0.05 * torch.randn_like(t))
    return m


def test_interpolation_is_elementwise_and_ends_are_the_inputs():
    a, b = _perturbed(ModelConfig(), 0).state_dict(), _perturbed(ModelConfig(), 1).state_dict()
    mid = interpolate_state_dicts(a, b, 0.25)
    for k in a:
        if a[k].is_floating_point():
            torch.testing.assert_close(mid[k], 0.75 * a[k] + 0.25 * b[k], rtol=1e-6, atol=1e-6)
        else:
            assert torch.equal(mid[k], b[k])
    for w, ref in ((0.0, a), (1.0, b)):
        out = interpolate_state_dicts(a, b, w)
        assert all(torch.equal(out[k], ref[k]) for k in a if a[k].is_floating_point())


def test_mismatches_and_bad_weights_are_refused():
    a = _perturbed(ModelConfig(), 0).state_dict()
    with pytest.raises(SoupError, match=r"\[0, 1\]"):
        interpolate_state_dicts(a, a, 1.5)
    with pytest.raises(SoupError, match="different layers"):
        interpolate_state_dicts(a, _perturbed(ModelConfig(inst_blocks=1), 1).state_dict(), 0.5)
    with pytest.raises(SoupError, match="does not fit"):
        soup_model(_perturbed(ModelConfig(c4=48), 0), _perturbed(ModelConfig(), 1), 0.5)


def test_smaller_a_counts_as_its_identity_blocks_and_the_cli_writes_a_checkpoint(tmp_path):
    small, big = _perturbed(ModelConfig(), 0), _perturbed(ModelConfig(inst_blocks=2), 1)
    x = torch.randn(1, 3, 64, 96)
    with torch.no_grad():  # weight 0: the smaller network's outputs, in the larger architecture
        out0, ref = soup_model(small, big, 0.0)(x), small(x)
    for k in ref:
        torch.testing.assert_close(out0[k], ref[k], rtol=1e-5, atol=1e-5)
    for name, m in (("a", small), ("b", big)):
        save_checkpoint(tmp_path / f"{name}.pt", m, TrainConfig(), {})
    assert main(["--a", str(tmp_path / "a.pt"), "--b", str(tmp_path / "b.pt"), "--weight", "0.5",
                 "--out", str(tmp_path / "s.pt")]) == 0
    model, ckpt = load_checkpoint(tmp_path / "s.pt")
    assert model.config.inst_blocks == 2 and '"weight_b": 0.5' in ckpt["info"]
    assert main(["--a", str(tmp_path / "b.pt"), "--b", str(tmp_path / "a.pt"), "--weight", "0.5",
                 "--out", str(tmp_path / "x.pt")]) == 2  # a larger than b: refused with a message
