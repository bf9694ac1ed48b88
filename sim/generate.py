"""Procedural orchard rows: ``generate_scene(seed)`` is a pure function of the seed.

A tall-spindle row (the thesis's orchard): trunks on one line at ``y_row``, branches as
trees of capsule segments drooping under their weight, side shoots with leaves, apples
hanging from petioles (some in touching clusters), 2-4 trellis wires, a wooden or iron
pole, grass, far trees of the next row, a sky and a sun. The robot station is fixed: the
base on a platform at the origin, facing the row, with the start pose below.
"""

from __future__ import annotations

import math

import numpy as np
from pomona.common import frames

from .scene import (
    APPLE_COLOURS,
    Apple,
    Background,
    BranchSegment,
    CollectionBox,
    FarTree,
    Leaf,
    Light,
    Lighting,
    Pole,
    Scene,
    Station,
    Wire,
)

BASE_HEIGHT_M = 0.75
# the collection box beside the robot (world +x, along the row), on a platform widened to carry it: the
# move to the box and back is a quarter turn of joint_1 instead of a half turn behind the robot (the
# planner's mean fastest drop from its pre-grasps, seeds 1000/1002/1003: 2.70 s here, 3.71 s behind)
BOX_CENTRE_XY_M = (0.35, 0.0)
PLATFORM_HALF_M = (0.42, 0.40)  # x from -0.32 to 0.52, y from -0.55 to 0.25
PLATFORM_CENTRE_XY_M = (0.10, -0.15)
# The fixed start pose (thesis section 5.4): the camera at base + (0, 0.40, 0.35) m in world,
# looking along +y and 40 degrees up into the canopy, image x along world +x. Found by IK on
# the twin's model with the largest margin to the joint limits (0.73 rad); see docs/SCENES.md.
START_JOINTS_RAD = (1.401, 1.19, 2.279, -0.16, 1.303, 2.335)
START_CAMERA_OFFSET_M = (0.0, 0.40, 0.35)
START_CAMERA_TILT_RAD = math.radians(40.0)
ROW_Y_RANGE_M = (0.55, 0.62)
CANOPY_HALF_DEPTH_M = 0.25
APPLE_X_SD_M = 0.30
APPLE_Z_MEAN_M = 1.2
APPLE_Z_SD_M = 0.30
N_APPLES = (20, 34)


def _v3(v) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def _v4(v) -> tuple[float, float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]), float(v[3]))


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _seg_point_dist(p0: np.ndarray, p1: np.ndarray, c: np.ndarray) -> float:
    d = p1 - p0
    t = float(np.clip(np.dot(c - p0, d) / max(np.dot(d, d), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(p0 + t * d - c))


TRELLIS_CLEARANCE_M = 0.002  # least gap between an apple and a wire or the pole


def _touches_trellis(apple: Apple, wires: list[Wire], poles: list[Pole]) -> bool:
    c = np.asarray(apple.centre_m)
    reach = apple.radius_m + TRELLIS_CLEARANCE_M
    if any(_seg_point_dist(np.asarray(w.p0_m), np.asarray(w.p1_m), c) < reach + w.radius_m for w in wires):
        return True
    for pole in poles:
        base = np.asarray(pole.base_m)
        top = base + np.array([0.0, 0.0, pole.height_m])
        if _seg_point_dist(base, top, c) < reach + pole.radius_m:
            return True
    return False


def _rgb_from_hsv(h: float, s: float, v: float) -> tuple[float, float, float]:
    i = int(h * 6.0) % 6
    f = h * 6.0 - int(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    return [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i]


class _Builder:
    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.branches: list[BranchSegment] = []
        self.leaves: list[Leaf] = []
        self.twigs: list[tuple[np.ndarray, np.ndarray, float, str]] = []  # thin segments for leaves/apples

    def r(self, a: float, b: float) -> float:
        return float(self.rng.uniform(a, b))

    def seg(self, tree: str, p0: np.ndarray, p1: np.ndarray, radius: float, kind: str, parent: str | None,
            rgba: tuple[float, float, float, float]) -> str:
        name = f"{tree}_s{len(self.branches)}"
        self.branches.append(BranchSegment(name, tree, _v3(p0), _v3(p1), float(radius),
                                           kind, parent, rgba))
        if radius <= 0.012:
            self.twigs.append((p0, p1, radius, name))
        return name

    def limb(self, tree: str, start: np.ndarray, direction: np.ndarray, length: float, r0: float, r1: float,
             parent: str, rgba, *, droop: float, shoots: bool, centre_xy: np.ndarray, half_xy: np.ndarray) -> None:
        n = max(2, int(length / self.r(0.06, 0.09)))
        seg_len = length / n
        p = start.copy()
        d = _unit(direction)
        prev = parent
        for k in range(n):
            rad = r0 + (r1 - r0) * k / max(n - 1, 1)
            q = p + d * seg_len
            # keep the canopy inside its trimmed box
            q[:2] = np.clip(q[:2], centre_xy - half_xy, centre_xy + half_xy)
            if np.linalg.norm(q - p) < 0.01:
                break
            prev = self.seg(tree, p, q, rad, "branch", prev, rgba)
            if shoots and self.rng.random() < 0.45:
                sd = _unit(d + self.rng.normal(0, 0.9, 3) + np.array([0, 0, 0.3]))
                self.limb(tree, q, sd, self.r(0.06, 0.18), max(0.0028, rad * 0.5), 0.0025, prev, rgba,
                          droop=droop, shoots=False, centre_xy=centre_xy, half_xy=half_xy)
            d = _unit(d + self.rng.normal(0, 0.12, 3) + np.array([0.0, 0.0, -droop]))
            p = q

    def leaves_on_twigs(self, density_per_m: float) -> None:
        for p0, p1, _rad, _seg in self.twigs:
            length = float(np.linalg.norm(p1 - p0))
            n = int(self.rng.poisson(density_per_m * length))
            axis = _unit(p1 - p0)
            for _ in range(n):
                t = self.rng.random()
                base = p0 + t * (p1 - p0)
                out = _unit(np.cross(axis, self.rng.normal(0, 1, 3)))
                half_len = self.r(0.022, 0.042)
                centre = base + out * (half_len + self.r(0.005, 0.02))
                normal = _unit(np.array([0.0, 0.0, 1.0]) + self.rng.normal(0, 0.7, 3))
                R = frames.frame_from_z_axis(normal, out + 0.4 * axis)
                q = frames.matrix_to_quat_xyzw(R)
                rgb = _rgb_from_hsv(self.r(0.20, 0.33), self.r(0.45, 0.85), self.r(0.22, 0.62))
                self.leaves.append(Leaf(
                    f"leaf_{len(self.leaves)}", _v3(centre),
                    (half_len, half_len * self.r(0.38, 0.55), 0.0012), _v4(q),
                    "ellipsoid" if self.rng.random() < 0.9 else "box", (*rgb, 1.0)))


def generate_scene(seed: int, *, n_apples: tuple[int, int] = N_APPLES, leaf_density_per_m: float = 85.0) -> Scene:
    """A new orchard row from ``seed`` (same seed, same scene)."""
    if not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    b = _Builder(seed)
    rng = b.rng
    h = BASE_HEIGHT_M
    y_row = b.r(*ROW_Y_RANGE_M)
    spacing = b.r(0.75, 1.0)
    x0 = b.r(-0.4, 0.4)
    tree_x = [x0 + k * spacing for k in range(-2, 3) if abs(x0 + k * spacing) < 1.25]
    bark = (b.r(0.30, 0.40), b.r(0.22, 0.29), b.r(0.15, 0.20), 1.0)
    for ti, tx in enumerate(tree_x):
        tree = f"tree{ti}"
        height = b.r(2.3, 2.9)
        r_base = b.r(0.035, 0.045)
        n_seg = int(height / 0.25)
        p = np.array([tx, y_row + b.r(-0.03, 0.03), 0.0])
        prev = None
        trunk_pts = []
        for k in range(n_seg):
            q = p + np.array([b.r(-0.015, 0.015), b.r(-0.015, 0.015), height / n_seg])
            rad = r_base + (0.012 - r_base) * k / (n_seg - 1)
            prev = b.seg(tree, p, q, rad, "trunk", prev, bark)
            trunk_pts.append((p.copy(), q.copy(), rad, prev))
            p = q
        centre_xy = np.array([tx, y_row])
        half_xy = np.array([0.5 * spacing + 0.12, CANOPY_HALF_DEPTH_M])
        z = b.r(0.55, 0.75)
        while z < height - 0.25:
            k = min(int(z / (height / n_seg)), n_seg - 1)
            p0, p1, trad, tname = trunk_pts[k]
            t = (z - p0[2]) / (p1[2] - p0[2])
            start = p0 + t * (p1 - p0)
            az = b.r(0, 2 * math.pi)
            elev = b.r(-0.05, 0.45)
            d = np.array([math.cos(az) * math.cos(elev), math.sin(az) * math.cos(elev), math.sin(elev)])
            frac = (z - 0.5) / (height - 0.5)
            length = b.r(0.25, 0.55) * (1.15 - 0.6 * frac)
            r0 = min(trad * 0.7, b.r(0.007, 0.016) * (1.1 - 0.5 * frac))
            b.limb(tree, start, d, length, max(r0, 0.004), 0.0028, tname, bark, droop=b.r(0.05, 0.16),
                   shoots=True, centre_xy=centre_xy, half_xy=half_xy)
            z += b.r(0.06, 0.14)
    # apples
    apples: list[Apple] = []
    target = int(rng.integers(n_apples[0], n_apples[1] + 1))
    twigs = [t for t in b.twigs if t[0][2] > 0.5]
    segs = [(np.array(s.p0_m), np.array(s.p1_m), s.radius_m) for s in b.branches]
    colour_names = list(APPLE_COLOURS)
    scene_colour_p = np.array([0.6, 0.2, 0.2])
    tries = 0

    def fits(c: np.ndarray, r: float, stem: np.ndarray) -> bool:
        if c[2] - r < 0.35:
            return False
        for a in apples:
            if np.linalg.norm(np.asarray(a.centre_m) - c) < a.radius_m + r - 1e-4:
                return False
        return all(_seg_point_dist(p0, p1, c) >= r + sr + 0.004 for p0, p1, sr in segs)

    def make_apple(c: np.ndarray, r: float, stem: np.ndarray, colour: str) -> Apple:
        base = np.array(APPLE_COLOURS[colour][:3])
        rgb = np.clip(base * b.r(0.8, 1.1) + rng.normal(0, 0.03, 3), 0, 1)
        return Apple(len(apples), _v3(c), float(r), colour, (float(rgb[0]), float(rgb[1]), float(rgb[2]), 1.0),
                     _v3(stem), 0.0015)

    while len(apples) < target and tries < 4000:
        tries += 1
        p0, p1, _rad, _name = twigs[int(rng.integers(len(twigs)))]
        front = min(p0[1], p1[1]) < y_row + 0.05
        if not front and rng.random() < 0.6:
            continue
        attach = p0 + b.r(0, 1) * (p1 - p0)
        # most apples in front of the robot, at the height of its workspace; fewer elsewhere
        if rng.random() > 0.05 + 0.95 * math.exp(-0.5 * (attach[0] / APPLE_X_SD_M) ** 2
                                                 - 0.5 * ((attach[2] - APPLE_Z_MEAN_M) / APPLE_Z_SD_M) ** 2):
            continue
        r = b.r(0.03, 0.05)
        pet = b.r(0.015, 0.03)
        c = attach + np.array([b.r(-0.012, 0.012), b.r(-0.012, 0.012), -(pet + r)])
        colour = colour_names[int(rng.choice(3, p=scene_colour_p))]
        if not fits(c, r, attach):
            continue
        apples.append(make_apple(c, r, attach, colour))
        if rng.random() < 0.35:  # a touching cluster of 2-3
            for _ in range(int(rng.integers(1, 3))):
                r2 = b.r(0.03, 0.05)
                az = b.r(0, 2 * math.pi)
                d = _unit(np.array([math.cos(az), math.sin(az), b.r(-0.3, 0.3)]))
                c2 = c + d * (r + r2)
                stem2 = c2 + np.array([0.0, 0.0, r2 + b.r(0.015, 0.03)])
                if fits(c2, r2, stem2) and len(apples) < target:
                    apples.append(make_apple(c2, r2, stem2, colour))
    b.leaves_on_twigs(leaf_density_per_m)
    # no leaf inside an apple
    if apples:
        ac = np.array([a.centre_m for a in apples])
        ar = np.array([a.radius_m for a in apples])
        keep = []
        for leaf in b.leaves:
            dist = np.linalg.norm(ac - np.asarray(leaf.centre_m), axis=1)
            if np.all(dist > ar + 0.6 * leaf.size_m[0]):
                keep.append(leaf)
        b.leaves = [Leaf(f"leaf_{i}", lf.centre_m, lf.size_m, lf.quat_xyzw, lf.shape, lf.rgba) for i, lf in enumerate(keep)]
    # trellis
    wires = []
    n_wires = int(rng.integers(2, 5))
    heights = np.sort(rng.uniform(0.8, 2.2, n_wires))
    for i in range(1, n_wires):
        heights[i] = max(heights[i], heights[i - 1] + 0.25)
    for i, wz in enumerate(heights):
        coated = bool(rng.random() < 0.4)
        wy = y_row + b.r(-0.025, 0.025)
        wires.append(Wire(f"wire_{i}", (-3.0, wy, float(wz)), (3.0, wy, float(wz + b.r(-0.02, 0.02))),
                          0.002 if coated else 0.001, coated,
                          (0.93, 0.93, 0.90, 1.0) if coated else (0.50, 0.52, 0.55, 1.0)))
    iron = bool(rng.random() < 0.4)
    for _ in range(20):
        px = b.r(-0.9, 0.9)
        if all(abs(px - tx) > 0.2 for tx in tree_x):
            break
    poles = [Pole("pole_0", (px, y_row, 0.0), b.r(2.4, 2.8), 0.03 if iron else b.r(0.05, 0.065),
                  "iron" if iron else "wood",
                  (0.45, 0.46, 0.48, 1.0) if iron else (b.r(0.40, 0.5), b.r(0.30, 0.36), b.r(0.20, 0.25), 1.0))]
    # The trellis is placed after the apples: drop any apple it passes through (a wire threading
    # an apple, an apple grown into the pole). Nothing else changes: no random draw is made, and
    # the other apples keep their ids.
    apples = [a for a in apples if not _touches_trellis(a, wires, poles)]
    # background and light
    far = [FarTree((float(x), y_row + b.r(2.6, 3.6), b.r(1.2, 1.6)), (b.r(0.5, 0.8), b.r(0.4, 0.6), b.r(1.0, 1.4)),
                   (*_rgb_from_hsv(b.r(0.22, 0.32), b.r(0.5, 0.8), b.r(0.18, 0.35)), 1.0))
           for x in np.arange(-6.0, 6.0, 0.9) + rng.uniform(-0.2, 0.2, 14)]
    sky = _rgb_from_hsv(b.r(0.55, 0.62), b.r(0.25, 0.5), b.r(0.75, 0.95))
    background = Background(ground_rgba=(*_rgb_from_hsv(b.r(0.2, 0.3), b.r(0.4, 0.6), b.r(0.35, 0.5)), 1.0),
                            ground_rgba2=(*_rgb_from_hsv(b.r(0.15, 0.3), b.r(0.4, 0.7), b.r(0.2, 0.32)), 1.0),
                            sky_top_rgb=sky, sky_bottom_rgb=(0.88, 0.91, 0.95), far_trees=far)
    el = b.r(math.radians(25), math.radians(75))
    az = b.r(0, 2 * math.pi)
    sun_dir = (-math.cos(el) * math.cos(az), -math.cos(el) * math.sin(az), -math.sin(el))
    sun = b.r(0.5, 0.85)
    lighting = Lighting(ambient=(b.r(0.25, 0.4),) * 3, headlight_diffuse=(0.12, 0.12, 0.12),
                        lights=[Light(_v3([-6.0 * v for v in sun_dir]), sun_dir, (sun, sun * 0.97, sun * 0.9),
                                      (0.15, 0.15, 0.15), True, True)])
    station = Station(base_m=(0.0, 0.0, h), base_yaw_rad=math.pi / 2, start_joints_rad=START_JOINTS_RAD,
                      platform_half_m=PLATFORM_HALF_M, platform_centre_xy_m=PLATFORM_CENTRE_XY_M,
                      box=CollectionBox(centre_m=(*BOX_CENTRE_XY_M, h + 0.01)))
    return Scene(f"seed{seed}", seed, station, poles, wires, b.branches, b.leaves, apples, background, lighting)
