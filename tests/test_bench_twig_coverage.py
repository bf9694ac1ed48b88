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


def _flat_render(depth_m: float, cls: int):
    """A 64x48 render of a wall ``depth_m`` in front of a camera at the origin looking along world z."""
    import numpy as np
    from pomona.common.frames import matrix_to_pose
    from pomona.common.messages import CameraIntrinsics, RgbdFrame, SimRenderReply

    K = CameraIntrinsics(64, 48, 50.0, 50.0, 32.0, 24.0)
    frame = RgbdFrame(0, 0, "camera_color_optical_frame", np.zeros((48, 64, 3), np.uint8),
                      np.full((48, 64), round(depth_m * 1000), np.uint16), 0.001, K, matrix_to_pose(np.eye(4)))
    return SimRenderReply(frame, 0.0, np.full((48, 64), cls, np.uint8), None)


def test_axis_visibility_tells_seen_occluded_unresolved_and_out_of_view_points():
    import numpy as np
    from pomona.common.messages import PixelClass

    pts = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [5.0, 0.0, 1.0], [0.0, 0.0, 2.9], [0.0, 0.0, 0.5]])
    # a surface at 1 m: the point there is seen; behind the camera or outside the image: out of view;
    # at 2.9 m behind the surface: occluded; at 0.5 m, in front of it, yet the depth there is not its
    # own (the twig did not show at that pixel): unresolved
    seen, occluded, unresolved, in_front = twig_coverage.axis_visibility(
        pts, 0.003, [_flat_render(1.0, PixelClass.LEAVES)], 3.0)
    assert seen.tolist() == [True, False, False, False, False]
    assert occluded.tolist() == [False, False, False, True, False]
    assert unresolved.tolist() == [False, False, False, False, True]
    assert in_front == {"leaves": 1}
    # no depth at all (sky): nothing is seen or occluded, everything in the image is unresolved
    seen, occluded, unresolved, _ = twig_coverage.axis_visibility(pts, 0.003, [_flat_render(0.0, PixelClass.BACKGROUND)],
                                                                  3.0)
    assert not seen.any() and not occluded.any() and unresolved.tolist() == [True, False, False, True, True]
    # a second view that sees the far point makes it seen; the depth limit puts it out of view
    seen, occluded, _, _ = twig_coverage.axis_visibility(pts, 0.003, [_flat_render(1.0, PixelClass.LEAVES),
                                                                      _flat_render(2.9, PixelClass.BRANCH)], 3.0)
    assert seen.tolist() == [True, False, False, True, False] and not occluded.any()
    seen, occluded, unresolved, _ = twig_coverage.axis_visibility(pts, 0.003, [_flat_render(1.0, PixelClass.LEAVES)],
                                                                  2.0)
    assert not seen[3] and not occluded[3] and not unresolved[3]


@pytest.mark.slow
def test_visibility_tells_a_twig_in_sight_from_one_no_view_pointed_at():
    """The same two twigs: tree0_s19 is seen by some view along much of its axis (the rest behind
    leaves), tree0_s61 in no view's image at all."""
    rows = {r["branch"]: r for r in twig_coverage.coverage(1070, {"tree0_s19": "x", "tree0_s61": "to_pregrasp"},
                                                           SESSION4_VIEWS, visibility=True)}
    assert rows["tree0_s19"]["seen"] > 0.3 and rows["tree0_s19"]["out_of_view"] == 0.0
    assert set(rows["tree0_s19"]["in_front"]) <= {"leaves", "apple", "branch"}
    assert rows["tree0_s61"]["out_of_view"] == 1.0 and rows["tree0_s61"]["seen"] == 0.0
