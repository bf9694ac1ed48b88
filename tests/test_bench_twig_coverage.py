"""``pomona bench twig_coverage``: were the branches a harvest hit in its planning scene?"""

from __future__ import annotations

import json

import pytest
from pomona.bench import twig_coverage


def test_hit_branches_reads_the_hard_branch_contacts_of_a_record_file(tmp_path):
    rec = tmp_path / "seed1070.jsonl"
    contacts = [{"hard": True, "object_class": "branch", "object_name": "tree0_s61", "segment": "to_pregrasp"},
                {"hard": False, "object_class": "leaf", "object_name": "leaf_3", "segment": "approach"},
                {"hard": True, "object_class": "pole", "object_name": "pole_0", "segment": "to_box"}]
    rec.write_text(json.dumps({"contacts": contacts}) + "\n\n" + json.dumps({"contacts": []}) + "\n")
    assert twig_coverage.hit_branches(rec) == {"tree0_s61": "to_pregrasp"}


SESSION4_VIEWS = ((0.0,) * 6, (0.0, 0.0, 0.0, 0.4, 0.0, 0.0), (-0.6, 0.0, 0.0, 0.0, 0.0, 0.0),
                  (0.0, 0.0, 0.0, 0.0, -0.4, 0.0))


@pytest.mark.slow
def test_coverage_tells_a_twig_the_views_saw_from_one_they_did_not():
    """Seed 1070, rebuilt from session 4's 4 observation poses with the twin's labels: twig tree0_s19
    (3 mm radius) is in the scene over its whole length, tree0_s61 (hit in a session-4 harvest) nowhere."""
    rows = {r["branch"]: r for r in twig_coverage.coverage(1070, {"tree0_s19": "x", "tree0_s61": "to_pregrasp"},
                                                           SESSION4_VIEWS)}
    assert rows["tree0_s19"]["covered"] == 1.0 and rows["tree0_s19"]["median_distance_mm"] < 10
    assert rows["tree0_s61"]["covered"] == 0.0 and rows["tree0_s61"]["median_distance_mm"] > 50
    with pytest.raises(ValueError, match="does not have"):
        twig_coverage.coverage(1070, {"tree9_s0": "x"})
