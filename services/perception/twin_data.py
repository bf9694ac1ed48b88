"""Labeled training/evaluation frames from the digital twin, with domain randomisation.

The twin is used in-process (no zenoh): a *frame source* is any callable
``source(seed, view, rng) -> LabeledSample`` (see :class:`FrameSource`); :func:`twin_source`
builds the one backed by ``pomona.sim``. Randomisation has two halves:

* scene side (:func:`randomise_scene`, before the MuJoCo model is built): light directions,
  colours and intensities, and the colour of leaves, apples, branches, ground and sky
  ("texture" as far as MuJoCo's flat materials go);
* camera side (:func:`randomise_camera`, on the rendered RGB): exposure, white balance, gamma,
  vignetting, Gaussian + shot noise, blur and JPEG compression. Labels are never changed.

Seed convention of this project: training scenes 10000 and up, held-out scenes 1000-1099.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol, cast

import cv2
import numpy as np
import pomona.sim  # noqa: F401  (first: sets MUJOCO_GL before anything imports mujoco)
from pomona.services.perception.datasets import LabeledSample, write_index, write_sample

TRAIN_SEEDS_FROM = 10000
HELD_OUT_SEEDS = range(1000, 1100)


class FrameSource(Protocol):
    def __call__(self, seed: int, view: int, rng: np.random.Generator) -> LabeledSample: ...


def randomise_camera(rgb: np.ndarray, rng: np.random.Generator, strength: float = 1.0) -> np.ndarray:
    """Photometric camera randomisation of a uint8 RGB image (labels unchanged)."""
    img = rgb.astype(np.float32) / 255.0
    h, w = img.shape[:2]
    gain = np.exp(rng.normal(0.0, 0.25 * strength))
    wb = np.exp(rng.normal(0.0, 0.06 * strength, 3))
    img = img * gain * wb
    gamma = np.exp(rng.normal(0.0, 0.15 * strength))
    img = np.clip(img, 0, 1) ** gamma
    if rng.random() < 0.5 * strength:
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((yy - h / 2) / (h / 2)) ** 2 + ((xx - w / 2) / (w / 2)) ** 2
        img *= (1.0 - rng.uniform(0.0, 0.35) * r2 / 2)[..., None]
    if rng.random() < 0.3 * strength:
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.3, 1.0))
    shot = rng.uniform(0.0, 0.02) * strength
    read = rng.uniform(0.0, 0.02) * strength
    img = img + rng.normal(0.0, 1.0, img.shape).astype(np.float32) * np.sqrt(np.clip(img, 0, 1) * shot**2 + read**2)
    out = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if rng.random() < 0.3 * strength:
        ok, enc = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(55, 95))])
        if ok:
            out = cv2.imdecode(enc, cv2.IMREAD_UNCHANGED)
    return out


def _jitter_rgba(rgba: Sequence[float], rng: np.random.Generator, sd: float) -> tuple[float, ...]:
    rgb = np.clip(np.asarray(rgba[:3], np.float64) * np.exp(rng.normal(0, sd, 3)), 0.0, 1.0)
    return (*rgb.tolist(), *list(rgba[3:]))


def randomise_scene(scene: Any, rng: np.random.Generator, strength: float = 1.0) -> Any:
    """Return a copy of a ``pomona.sim.scene.Scene`` with randomised lights and colours.

    Works on the dataclasses generically: every field named ``*rgba*`` is colour-jittered, every
    light's ``diffuse`` scaled and its ``direction`` tilted. Geometry is untouched, so labels and
    ground truth stay valid.
    """
    def visit(obj: Any, depth: int = 0) -> Any:
        if depth > 6:
            return obj
        if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
            changes = {}
            for f in dataclasses.fields(obj):
                v = getattr(obj, f.name)
                if ("rgba" in f.name or f.name.endswith("_rgb")) and isinstance(v, tuple | list) and len(v) in (3, 4):
                    changes[f.name] = cast(Any, type(v))(_jitter_rgba(v, rng, 0.12 * strength))
                elif f.name == "rgba" and v is None and hasattr(obj, "colour_rgba"):
                    changes[f.name] = tuple(_jitter_rgba(obj.colour_rgba(), rng, 0.12 * strength))
                elif f.name == "ambient" and isinstance(v, tuple | list) and len(v) == 3:
                    a = float(np.exp(rng.normal(0, 0.3 * strength)))
                    changes[f.name] = cast(Any, type(v))(float(np.clip(c * a, 0, 1)) for c in v)
                elif f.name == "diffuse" and isinstance(v, tuple | list) and len(v) == 3:
                    s = float(np.exp(rng.normal(0, 0.3 * strength)))
                    changes[f.name] = cast(Any, type(v))(float(np.clip(c * s, 0, 1.5)) for c in v)
                elif f.name == "direction" and isinstance(v, tuple | list) and len(v) == 3:
                    d = np.asarray(v, np.float64) + rng.normal(0, 0.3 * strength, 3)
                    d = d / max(float(np.linalg.norm(d)), 1e-9)
                    changes[f.name] = cast(Any, type(v))(d.tolist())
                elif isinstance(v, list) and v and dataclasses.is_dataclass(v[0]):
                    changes[f.name] = [visit(x, depth + 1) for x in v]
                elif dataclasses.is_dataclass(v):
                    changes[f.name] = visit(v, depth + 1)
            return dataclasses.replace(obj, **changes) if changes else obj
        return obj

    return visit(scene)


# joint-space spread of the extra views around the start pose (rad): the camera looks at other
# parts of the canopy from other distances, as the arm does between picks
VIEW_JOINT_SD_RAD = (0.30, 0.15, 0.20, 0.30, 0.25, 0.40)


class TwinFrameSource:
    """Renders labeled frames of generated twin scenes in-process (``pomona.sim``, MuJoCo offscreen).

    View 0 of a seed is the thesis's start pose; views >= 1 perturb the arm's joints around it
    (:data:`VIEW_JOINT_SD_RAD`). Scene randomisation is drawn once per seed, camera randomisation
    per frame. The last scene's model and renderer are cached, so several views of one seed are cheap.
    With ``depth``, each sample also carries the depth the camera would report (the twin's D435i model,
    ``pomona.sim.noise``, its noise seeded by ``[seed, view, 8]``) and the camera's intrinsics.
    """

    def __init__(self, randomise: bool = True, depth: bool = True) -> None:
        self.randomise = randomise
        self.depth = depth
        self._seed: int | None = None
        self._built: Any = None
        self._renderer: Any = None
        self._scene: Any = None

    def _load(self, seed: int) -> None:
        from pomona.sim.generate import generate_scene
        from pomona.sim.mjcf import build_model
        from pomona.sim.render import CameraRenderer

        self.close()
        scene = generate_scene(seed)
        if self.randomise:
            scene = randomise_scene(scene, np.random.default_rng([seed, 11]))
        self._built = build_model(scene)
        self._renderer = CameraRenderer(self._built, scene.sensor.width, scene.sensor.height)
        self._scene = scene
        self._seed = seed

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
        self._renderer = None
        self._seed = None

    def __call__(self, seed: int, view: int, rng: np.random.Generator) -> LabeledSample:
        import mujoco

        if self._seed != seed:
            self._load(seed)
        built = self._built
        data = mujoco.MjData(built.model)
        joints = np.asarray(self._scene.station.start_joints_rad, np.float64)
        if view > 0:
            joints = joints + rng.normal(0.0, VIEW_JOINT_SD_RAD)
            lo = built.model.jnt_range[:, 0]
            hi = built.model.jnt_range[:, 1]
            jid = [int(np.flatnonzero(built.model.jnt_qposadr == a)[0]) for a in built.arm_qpos_adr]
            joints = np.clip(joints, lo[jid] + 1e-3, hi[jid] - 1e-3)
        data.qpos[built.arm_qpos_adr] = joints
        mujoco.mj_forward(built.model, data)
        out = self._renderer.render(data, labels=True)
        rgb = randomise_camera(out.color, rng) if self.randomise else out.color
        meta = {"seed": seed, "view": view, "joints_rad": joints.tolist(), "randomised": self.randomise,
                "scene_id": self._scene.scene_id}
        sample = LabeledSample(f"s{seed:06d}_v{view:02d}", rgb, out.class_id.astype(np.uint8),
                               out.instance_id.astype(np.int32), meta)
        if self.depth:
            from pomona.sim.noise import apply_depth_model
            from pomona.sim.render import intrinsics_for

            sensor = self._scene.sensor
            sample.depth = apply_depth_model(out.depth_m, sensor, np.random.default_rng([seed, view, 8]), 0.001)
            sample.depth_scale_m = 0.001
            sample.intrinsics = intrinsics_for(sensor.width, sensor.height, sensor.fy_px)
        return sample


def twin_source(randomise: bool = True, depth: bool = True) -> TwinFrameSource:
    """The frame source backed by the twin (``pomona.sim``), rendering in-process."""
    return TwinFrameSource(randomise, depth)


def generate_dataset(seeds: Sequence[int], out_dir: str | Path, views_per_scene: int = 1, randomise: bool = True,
                     progress: bool = True, source: FrameSource | None = None, depth: bool = True) -> int:
    """Render ``views_per_scene`` labeled frames of every seed's scene into a dataset folder (with depth
    unless ``depth`` is False; ``source`` overrides the twin)."""
    from tqdm import tqdm

    src = source or twin_source(randomise, depth)
    out = Path(out_dir)
    metas = []
    jobs = [(s, v) for s in seeds for v in range(views_per_scene)]
    for seed, view in tqdm(jobs, desc="render", disable=not progress):
        rng = np.random.default_rng([seed, view, 7])
        sample = src(seed, view, rng)
        write_sample(out, sample)
        metas.append({"name": sample.name, **{k: _jsonable(v) for k, v in sample.meta.items()}, **sample.depth_meta()})
    write_index(out, source="twin", samples_meta=metas,
                extra={"seeds": [int(s) for s in seeds], "views_per_scene": views_per_scene, "randomised": randomise})
    close = getattr(src, "close", None)
    if close is not None:
        close()
    return len(metas)


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    return v


__all__ = ["HELD_OUT_SEEDS", "TRAIN_SEEDS_FROM", "FrameSource", "generate_dataset", "randomise_camera",
           "randomise_scene", "twin_source"]
