"""The twin's scene model: generation is deterministic, the JSON format round-trips, bad files fail clearly."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pomona.sim  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
import pytest
from pomona.common.messages import PixelClass
from pomona.sim import mjcf
from pomona.sim.generate import generate_scene
from pomona.sim.scene import SceneError, from_dict, from_json, load_scene, save_scene, to_dict, to_json

DATA = Path(__file__).parent / "data"
SIMPLE = DATA / "sim_simple_row.json"


@pytest.fixture(scope="module")
def scene7():
    return generate_scene(7)


def test_same_seed_same_scene(scene7):
    again = generate_scene(7)
    assert to_json(again) == to_json(scene7)
    assert to_json(generate_scene(8)) != to_json(scene7)


def test_generated_content(scene7):
    s = scene7
    assert 2 <= len(s.wires) <= 4
    assert {w.coated for w in generate_scene(3).wires} | {w.coated for w in s.wires} == {True, False}
    assert all(w.radius_m in (0.001, 0.002) for w in s.wires)
    assert len(s.poles) == 1
    assert any(b.kind == "trunk" for b in s.branches)
    diam = [2 * b.radius_m for b in s.branches if b.kind == "branch"]
    assert min(diam) >= 0.005 - 1e-9 and max(diam) <= 0.040 + 1e-9
    assert len(s.leaves) >= 300
    assert 15 <= len(s.apples) <= 40
    assert all(0.03 <= a.radius_m <= 0.05 for a in s.apples)
    assert {a.colour for a in s.apples} <= {"red", "green", "yellow"}
    # some apples touch (clusters): centre distance equals the sum of radii
    def touching(scene):
        return [(a, b) for i, a in enumerate(scene.apples) for b in scene.apples[i + 1:]
                if abs(math.dist(a.centre_m, b.centre_m) - a.radius_m - b.radius_m) < 1e-6]
    assert touching(s)
    # and no two apples overlap
    assert all(math.dist(a.centre_m, b.centre_m) >= a.radius_m + b.radius_m - 1e-6
               for i, a in enumerate(s.apples) for b in s.apples[i + 1:])
    n_geoms = mjcf.build_model(s).model.ngeom
    assert 1000 <= n_geoms <= 3500, n_geoms


def _segment_distance(p0, p1, c) -> float:
    p0, p1, c = (np.asarray(v, float) for v in (p0, p1, c))
    t = np.clip(np.dot(c - p0, p1 - p0) / np.dot(p1 - p0, p1 - p0), 0.0, 1.0)
    return float(np.linalg.norm(p0 + t * (p1 - p0) - c))


@pytest.mark.parametrize("seed", [1004, 1009, 1019])  # each had apples threaded on a wire or inside the pole
def test_no_apple_touches_the_trellis(seed):
    s = generate_scene(seed)
    for a in s.apples:
        for w in s.wires:
            assert _segment_distance(w.p0_m, w.p1_m, a.centre_m) >= a.radius_m + w.radius_m, (a.apple_id, w.name)
        for p in s.poles:
            top = (p.base_m[0], p.base_m[1], p.base_m[2] + p.height_m)
            assert _segment_distance(p.base_m, top, a.centre_m) >= a.radius_m + p.radius_m, (a.apple_id, p.name)
    ids = [a.apple_id for a in s.apples]
    assert len(set(ids)) == len(ids)
    assert max(ids) >= len(ids), "the apples left keep their ids, so some ids are missing"


def test_json_round_trip(scene7, tmp_path):
    assert from_json(to_json(scene7)) == scene7
    p = tmp_path / "s.json"
    save_scene(scene7, p)
    assert load_scene(p) == scene7


def test_hand_written_file_loads_and_builds():
    s = load_scene(SIMPLE)
    assert s.scene_id == "simple_row" and s.seed == -1
    assert [a.apple_id for a in s.apples] == [0, 1]
    assert s.apples[1].stem_top() == (0.5, 1.3, 2.2 + 0.035 + 0.025)  # default petiole
    built = mjcf.build_model(s)
    g = built.geoms
    by_name = dict(zip(g.name, range(len(g.name)), strict=True))
    assert g.pixel_class[by_name["wire_bare"]] == PixelClass.METAL_WIRE
    assert g.pixel_class[by_name["pole_wood"]] == PixelClass.BRANCH
    assert g.pixel_class[by_name["trunk_0"]] == PixelClass.BRANCH and g.hard[by_name["trunk_0"]]
    assert g.pixel_class[by_name["leaf_1"]] == PixelClass.LEAVES and not g.hard[by_name["leaf_1"]]
    assert g.apple_id[by_name["apple_0"]] == 0 and g.pixel_class[by_name["apple_0"]] == PixelClass.APPLE


@pytest.mark.parametrize(("mutate", "path"), [
    (lambda d: d["apples"][0].update(radius_m=-0.04), "apples[0].radius_m"),
    (lambda d: d["apples"][0].update(radius_m="big"), "apples[0].radius_m"),
    (lambda d: d["wires"][0].pop("p0_m"), "wires[0].p0_m"),
    (lambda d: d["leaves"][0].update(colour=[1, 0, 0]), "leaves[0].colour"),
    (lambda d: d["poles"][0].update(material="plastic"), "poles[0].material"),
    (lambda d: d["branches"][1].update(parent="nope"), "branches[1].parent"),
    (lambda d: d["apples"][1].update(apple_id=0), "apples[1].apple_id"),
    (lambda d: d.update(version=99), "version"),
    (lambda d: d["station"].update(base_m=[0, 0]), "station.base_m"),
])
def test_bad_scene_names_the_field(mutate, path):
    d = json.loads(SIMPLE.read_text())
    mutate(d)
    with pytest.raises(SceneError) as e:
        from_dict(d)
    assert e.value.path == path, str(e.value)


def test_bad_json_and_missing_file(tmp_path):
    with pytest.raises(SceneError, match="valid JSON"):
        from_json("{not json")
    with pytest.raises(FileNotFoundError):
        load_scene(tmp_path / "missing.json")
    with pytest.raises(ValueError, match="seed"):
        generate_scene(-1)


def test_to_dict_has_format_header(scene7):
    d = to_dict(scene7)
    assert d["format"] == "pomona-scene" and d["version"] == 1
