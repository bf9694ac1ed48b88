"""Sphere fits (robust vs the thesis baseline), grasp orientation and the apple queue."""

from __future__ import annotations

import math

import numpy as np
import pytest
from perception_synth import partial_sphere_cloud
from pomona.common import frames
from pomona.common.messages import AppleDetection
from pomona.services.perception import apples as ap


def _random_apple(rng):
    c = np.array([rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15), rng.uniform(0.35, 0.9)])
    return c, rng.uniform(0.03, 0.05)


def test_algebraic_fit_is_exact_without_noise():
    rng = np.random.default_rng(0)
    c, r = np.array([0.1, -0.05, 0.6]), 0.04
    p = partial_sphere_cloud(rng, c, r, n=200, outlier_fraction=0.0, fx=1e9)  # fx huge: no noise
    cc, rr = ap.fit_sphere_algebraic(p)
    np.testing.assert_allclose(cc, c, atol=1e-9)
    assert abs(rr - r) < 1e-9


def test_robust_fit_beats_the_thesis_baseline_on_noisy_caps_with_outliers():
    tool_cam = np.array([0.0, 0.055, 0.08])
    err = {ap.ROBUST: [], ap.THESIS_BASELINE: []}
    rerr = {ap.ROBUST: [], ap.THESIS_BASELINE: []}
    for seed in range(40):
        rng = np.random.default_rng(seed)
        c, r = _random_apple(rng)
        p = partial_sphere_cloud(rng, c, r, n=600, cap_deg=rng.uniform(50, 80), outlier_fraction=0.15)
        robust = ap.fit_sphere_robust(p, rng=np.random.default_rng(seed))
        base = ap.fit_thesis_baseline(p, tool_cam)
        for fit in (robust, base):
            err[fit.method].append(np.linalg.norm(fit.centre_m - c))
            rerr[fit.method].append(abs(fit.radius_m - r))
    med = {k: float(np.median(v)) for k, v in err.items()}
    rmed = {k: float(np.median(v)) for k, v in rerr.items()}
    assert med[ap.ROBUST] < 0.003, med
    assert rmed[ap.ROBUST] < 0.002, rmed
    assert med[ap.ROBUST] < 0.5 * med[ap.THESIS_BASELINE], med
    assert rmed[ap.ROBUST] < rmed[ap.THESIS_BASELINE], rmed


def test_robust_fit_keeps_the_radius_in_range():
    rng = np.random.default_rng(7)
    c = np.array([0.0, 0.0, 0.5])
    # a nearly flat patch (a huge sphere) must not come back as a 1 m apple
    p = partial_sphere_cloud(rng, c + np.array([0, 0, 0.95]), 1.0, n=400, cap_deg=3, outlier_fraction=0.0)
    fit = ap.fit_sphere_robust(p)
    lo, hi = ap.RobustFitConfig().radius_range_m
    assert lo <= fit.radius_m <= hi
    assert fit.radius_clamped
    with pytest.raises(ap.SphereFitError, match="at least"):
        ap.fit_sphere_robust(p[:5])


def test_thesis_baseline_is_the_thesis_formula():
    p = np.array([[0.0, 0.0, 1.0], [0.1, 0.0, 1.0], [0.0, 0.1, 1.0], [0.1, 0.1, 1.2], [0.05, 0.05, 1.1]])
    tool = np.array([0.0, 0.0, 0.0])
    fit = ap.fit_thesis_baseline(p, tool, ap.BaselineConfig(shift_m=0.03, radius_fraction=0.2))
    mean = p.mean(axis=0)
    centre = mean + 0.03 * mean / np.linalg.norm(mean)
    np.testing.assert_allclose(fit.centre_m, centre)
    d = np.sort(np.linalg.norm(p - centre, axis=1))
    assert fit.radius_m == pytest.approx(d[:1].mean())  # 20 % of 5 points = 1


def _rot(q):
    return frames.quat_xyzw_to_matrix(q)


@pytest.mark.parametrize("apple", [(0.6, 0.7, 0.9), (0.3, 0.5, 0.2), (-0.2, 0.6, 0.45)])
def test_grasp_orientation_follows_the_thesis(apple):
    tool = np.array([0.3, 0.2, 0.45])
    apple = np.array(apple)
    v = (apple - tool) / np.linalg.norm(apple - tool)
    lit = _rot(ap.grasp_orientation_thesis_literal(tool, apple))
    # reference: rotation z -> v by the thesis's axis/angle, then Ry(180) and Rz(90) in the current frame
    axis = np.cross([0, 0, 1.0], v)
    r0 = frames.axis_angle_to_matrix(axis, math.acos(v[2]))
    ref = r0 @ frames.rot_y(math.pi) @ frames.rot_z(math.pi / 2)
    np.testing.assert_allclose(lit, ref, atol=1e-12)
    np.testing.assert_allclose(lit[:, 2], -v, atol=1e-12)  # the thesis's frame looks back at the tool
    wire = _rot(ap.grasp_orientation(tool, apple))
    np.testing.assert_allclose(wire[:, 2], v, atol=1e-12)  # on the wire z is the approach
    np.testing.assert_allclose(wire[:, 0], lit[:, 0], atol=1e-12)  # same finger axis
    np.testing.assert_allclose(wire @ wire.T, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("dz", [1.0, -1.0])
def test_grasp_orientation_degenerate_vertical_direction(dz):
    tool = np.array([0.1, 0.2, 0.5])
    apple = tool + np.array([0.0, 0.0, 0.3 * dz])
    for fn, sign in ((ap.grasp_orientation, 1.0), (ap.grasp_orientation_thesis_literal, -1.0)):
        q = fn(tool, apple)
        assert np.all(np.isfinite(q)) and abs(np.linalg.norm(q) - 1) < 1e-12
        r = _rot(q)
        np.testing.assert_allclose(r[:, 2], [0, 0, sign * dz], atol=1e-12)
        # continuous with a nearly vertical direction (no flip of the approach axis)
        r_near = _rot(fn(tool, apple + np.array([1e-7, 0, 0])))
        np.testing.assert_allclose(r_near[:, 2], r[:, 2], atol=1e-5)
    with pytest.raises(ValueError, match="distinct"):
        ap.grasp_orientation(tool, tool)


def _det(i, dist, z=0.5, conf=0.9):
    return AppleDetection(apple_id=i, centre_world_m=np.array([0.0, 0.5, z]),
                          orientation_world_xyzw=np.array([0, 0, 0, 1.0]), radius_m=0.04,
                          distance_to_camera_m=dist, confidence=conf)


def test_queue_pops_nearest_first_then_reports_empty():
    q = ap.AppleQueue("nearest")
    q.replace([_det(1, 0.9), _det(2, 0.4), _det(3, 0.6)])
    got = []
    while True:
        d, left = q.pop()
        if d is None:
            assert left == 0
            break
        got.append((d.apple_id, left))
    assert got == [(2, 2), (3, 1), (1, 0)]
    with pytest.raises(ValueError, match="queue order"):
        ap.AppleQueue("random")


def test_petiole_sits_on_top_of_the_apple():
    bottom, top = ap.petiole_segment_world(np.array([0.1, 0.5, 0.8]), 0.04, ap.PetioleConfig(length_m=0.03))
    np.testing.assert_allclose(bottom, [0.1, 0.5, 0.84])
    np.testing.assert_allclose(top, [0.1, 0.5, 0.87])


# --------------------------------------------------------------------------- plausibility check


def _fit(**kw):
    base = dict(centre_m=np.array([0.0, 0.0, 0.5]), radius_m=0.04, n_points=1000, n_inliers=950, rms_m=0.001,
                method=ap.ROBUST, radius_clamped=False)
    base.update(kw)
    return ap.SphereFit(**base)


def test_plausible_fit_passes_and_each_check_names_itself():
    cfg = ap.PlausibilityConfig()
    assert ap.implausibility(_fit(), 0.8, cfg) is None
    cases = {
        "points": _fit(n_points=cfg.min_points - 1, n_inliers=cfg.min_points - 1),
        "rms": _fit(rms_m=cfg.max_rms_m * 1.5),
        "inliers": _fit(n_inliers=400),
        "clamped": _fit(radius_clamped=True, radius_m=0.06),
        "radius": _fit(method=ap.THESIS_BASELINE, radius_m=0.08, n_inliers=1000),
    }
    for check, fit in cases.items():
        why = ap.implausibility(fit, 0.8, cfg)
        assert why is not None and why.startswith(f"implausible {check}:"), (check, why)
    why = ap.implausibility(_fit(), cfg.min_confidence / 2, cfg)
    assert why is not None and why.startswith("implausible confidence:")
    # 1000 points on a 20000-pixel mask: most of the mask has no depth
    assert ap.implausibility(_fit(), 0.8, cfg, mask_px=1200) is None
    why = ap.implausibility(_fit(), 0.8, cfg, mask_px=20000)
    assert why is not None and why.startswith("implausible depth:")
    # the baseline has no meaningful RMS / inliers: only the generic checks apply to it
    assert ap.implausibility(_fit(method=ap.THESIS_BASELINE, rms_m=0.02, n_inliers=1000), 0.8, cfg) is None
    # disabled: everything passes
    off = ap.PlausibilityConfig(enabled=False)
    assert all(ap.implausibility(f, 0.0, off) is None for f in cases.values())


def test_plausibility_rejects_a_flat_patch_and_keeps_a_real_cap():
    rng = np.random.default_rng(3)
    cap = partial_sphere_cloud(rng, np.array([0.05, 0.0, 0.6]), 0.04, n=800, outlier_fraction=0.05)
    flat = partial_sphere_cloud(rng, np.array([0.0, 0.0, 1.55]), 1.0, n=800, cap_deg=3, outlier_fraction=0.0)
    ok, bad = ap.fit_sphere_robust(cap, rng=rng), ap.fit_sphere_robust(flat, rng=rng)
    assert ap.implausibility(ok, 0.9 * ok.inlier_fraction) is None
    why = ap.implausibility(bad, 0.9 * bad.inlier_fraction)
    # a 1 m sphere's cap is no apple: its radius gets clamped, so few points lie on the fitted sphere
    assert bad.radius_clamped
    assert why is not None and why.split(":")[0] in ("implausible inliers", "implausible clamped", "implausible rms")


def test_plausibility_config_is_validated():
    with pytest.raises(ValueError, match="radius_range_m"):
        ap.PlausibilityConfig(radius_range_m=(0.05, 0.03))
    with pytest.raises(ValueError, match="min_confidence"):
        ap.PlausibilityConfig(min_confidence=1.5)
    with pytest.raises(ValueError, match="min_depth_fraction"):
        ap.PlausibilityConfig(min_depth_fraction=-0.1)
    with pytest.raises(ValueError, match="max_rms_m"):
        ap.PlausibilityConfig(max_rms_m=0.0)


@pytest.mark.parametrize("fixed", [False, True], ids=["free_radius", "fixed_radius"])
def test_compiled_gauss_newton_matches_the_numpy_reference(fixed):
    from perception_synth import d435_rms_m
    from pomona.services.perception.apples import _gauss_newton, _gauss_newton_reference

    rng = np.random.default_rng(21)
    for k in range(20):
        centre = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(0.35, 1.5)])
        radius = rng.uniform(0.025, 0.06)
        pts = partial_sphere_cloud(rng, centre, radius, n=int(rng.integers(20, 900)), outlier_fraction=0.1 * (k % 2))
        start = centre + rng.normal(0, 0.01, 3)
        r_start = radius * 1.1 if fixed else None
        for iters in (1, 3, 15):
            c_ref, r_ref = _gauss_newton_reference(pts, start, r_start, iters)
            c_fast, r_fast = _gauss_newton(pts, start, r_start, iters)
            assert np.allclose(c_fast, c_ref, rtol=0, atol=1e-10) and abs(r_fast - r_ref) < 1e-10
        if not fixed and k % 2 == 0:  # converged near the true sphere on points without outliers
            c15, r15 = _gauss_newton(pts, start, None, 15)
            tol = max(2e-3, 2 * float(d435_rms_m(centre[2])))
            assert np.linalg.norm(c15 - centre) < tol and abs(r15 - radius) < tol
    # a degenerate cloud (one point repeated): both take the same (tiny) steps, neither raises
    same = np.repeat(np.array([[0.0, 0.0, 0.5]]), 10, axis=0)
    start = np.array([0.0, 0.0, 0.55])
    a, b = _gauss_newton_reference(same, start, None, 5), _gauss_newton(same, start, None, 5)
    assert np.allclose(a[0], b[0], atol=1e-9) and abs(a[1] - b[1]) < 1e-9


def test_compiled_inlier_counts_match_numpy():
    from pomona.services.perception.apples import _inlier_counts_reference
    from pomona.services.perception.sphere_kernel import inlier_counts

    rng = np.random.default_rng(5)
    pts = partial_sphere_cloud(rng, np.array([0.05, -0.02, 0.8]), 0.04, n=700, outlier_fraction=0.2)
    centres = np.array([0.05, -0.02, 0.8]) + rng.normal(0, 0.01, (64, 3))
    radii = rng.uniform(0.03, 0.05, 64)
    for tau in (0.001, 0.003, 0.01):
        assert np.array_equal(inlier_counts(pts, centres, radii, tau), _inlier_counts_reference(pts, centres, radii, tau))
    assert inlier_counts(pts, np.zeros((0, 3)), np.zeros(0), 0.01).shape == (0,)


def test_the_robust_fit_is_the_same_with_the_compiled_loops_and_with_numpy():
    import dataclasses

    rng = np.random.default_rng(8)
    for k in range(30):
        centre = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(0.35, 1.4)])
        pts = partial_sphere_cloud(rng, centre, rng.uniform(0.02, 0.07), n=int(rng.integers(15, 4000)))
        cfg = ap.RobustFitConfig(seed=k)
        a = ap.fit_sphere_robust(pts, cfg=cfg)
        b = ap.fit_sphere_robust(pts, cfg=dataclasses.replace(cfg, compiled=False))
        assert np.allclose(a.centre_m, b.centre_m, rtol=0, atol=1e-9) and abs(a.radius_m - b.radius_m) < 1e-9
        assert (a.n_inliers, a.radius_clamped) == (b.n_inliers, b.radius_clamped)


def test_sphere_fit_bench_runs_and_checks_the_two_loops_agree(tmp_path):
    import json

    from pomona.bench import sphere_fit

    assert sphere_fit.main(["--out", str(tmp_path), "--clouds", "1", "--repeats", "1"]) == 0
    r = json.loads((tmp_path / "sphere_fit.json").read_text())
    assert r["n_clouds"] == 3 and set(r["settings"]) == {"apple_estimate", "depth_grouping"}
    for s in r["settings"].values():
        assert s["max_centre_difference_m"] <= 1e-9 and s["ms_per_fit_median"]["compiled"] > 0
