"""Offscreen rendering of the wrist camera: colour and depth from one pass, labels from a second.

``MUJOCO_GL`` must be set before mujoco is imported; ``pomona.sim`` defaults it to
``osmesa`` (software, no display needed). Depth is metric z-depth along the
optical axis, from the same render as the colour, so it is aligned pixel for pixel. Labels
come from MuJoCo's segmentation render (geom ids) mapped through the model's
:class:`~pomona.sim.mjcf.GeomTable` to :class:`PixelClass` and apple ids.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

import mujoco
import numpy as np
from mujoco.rendering.classic import gl_context  # picks the backend named by MUJOCO_GL
from pomona.common.messages import CameraIntrinsics, PixelClass

from .mjcf import BuiltModel


def intrinsics_for(width: int, height: int, fy_px: float) -> CameraIntrinsics:
    """MuJoCo's pinhole: square pixels, principal point at the image centre (pixel centres at integers)."""
    return CameraIntrinsics(width=width, height=height, fx=fy_px, fy=fy_px, cx=(width - 1) / 2.0,
                            cy=(height - 1) / 2.0, model="none", coeffs=[0.0] * 5)


@dataclass
class RenderOutput:
    color: np.ndarray  # (H, W, 3) uint8 RGB
    depth_m: np.ndarray  # (H, W) float32 z-depth, noise-free; >= far plane where nothing was hit
    class_id: np.ndarray | None = None  # (H, W) uint8 PixelClass
    instance_id: np.ndarray | None = None  # (H, W) int32 apple id, -1 none
    geom_id: np.ndarray | None = None  # (H, W) int32 MuJoCo geom id, -1 none


class CameraRenderer:
    """Renders ``built.camera_id`` of one model. Not thread-safe: one renderer per thread."""

    def __init__(self, built: BuiltModel, width: int, height: int, max_geom: int = 20000) -> None:
        self.built = built
        self.model = built.model
        self.width, self.height = width, height
        if gl_context.GLContext is None:
            raise RuntimeError(f"no OpenGL backend for MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}")
        self._gl = gl_context.GLContext(width, height)
        self._gl.make_current()
        self._ctx = mujoco.MjrContext(self.model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._ctx)
        self._ctx.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(self.model, maxgeom=max_geom)
        self._opt = mujoco.MjvOption()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = built.camera_id
        self._rect = mujoco.MjrRect(0, 0, width, height)
        extent = self.model.stat.extent
        self.znear_m = float(self.model.vis.map.znear * extent)
        self.zfar_m = float(self.model.vis.map.zfar * extent)
        self.last_timings_ms: dict[str, float] = {}

    def close(self) -> None:
        if self._ctx is not None:
            self._gl.make_current()
            self._ctx.free()
            self._ctx = None
            self._gl.free()

    def _update(self, data: mujoco.MjData) -> None:
        mujoco.mjv_updateScene(self.model, data, self._opt, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL.value,
                               self._scene)

    def _linear_depth(self, buf: np.ndarray) -> np.ndarray:
        # same mapping as mujoco.Renderer for mjDEPTH_ZEROFAR
        zf, zn = np.float32(self.zfar_m), np.float32(self.znear_m)
        c = np.float32(-0.5) * (-(zf + zn) / (zf - zn)) - np.float32(0.5)
        d = np.float32(-0.5) * (-(np.float32(2) * zf * zn) / (zf - zn))
        return (d / (buf.astype(np.float64) + c)).astype(np.float32)

    def render(self, data: mujoco.MjData, *, labels: bool = True) -> RenderOutput:
        """Colour and depth from one draw; labels (if asked) from a second. ``last_timings_ms`` has the parts."""
        t0 = time.perf_counter()
        self._gl.make_current()
        self._update(data)
        rgb = np.empty((self.height, self.width, 3), np.uint8)
        depth = np.empty((self.height, self.width), np.float32)
        t1 = time.perf_counter()
        mujoco.mjr_render(self._rect, self._scene, self._ctx)
        mujoco.mjr_readPixels(rgb, None, self._rect, self._ctx)
        color = np.ascontiguousarray(np.flipud(rgb))
        t2 = time.perf_counter()
        mujoco.mjr_readPixels(None, depth, self._rect, self._ctx)
        out = RenderOutput(color, np.ascontiguousarray(np.flipud(self._linear_depth(depth))))
        t3 = time.perf_counter()
        self.last_timings_ms = {"scene_update": 1e3 * (t1 - t0), "rgb": 1e3 * (t2 - t1), "depth": 1e3 * (t3 - t2)}
        if labels:
            geom = self.render_geom_ids()
            table = self.built.geoms
            cls = np.where(geom >= 0, table.pixel_class[np.maximum(geom, 0)], PixelClass.BACKGROUND).astype(np.uint8)
            inst = np.where(geom >= 0, table.apple_id[np.maximum(geom, 0)], -1).astype(np.int32)
            out.class_id, out.instance_id, out.geom_id = cls, inst, geom
            self.last_timings_ms["labels"] = 1e3 * (time.perf_counter() - t3)
        return out

    def render_geom_ids(self) -> np.ndarray:
        """Geom id per pixel (-1: sky) for the scene last updated by :meth:`render`."""
        flags = self._scene.flags
        old_seg, old_id = flags[mujoco.mjtRndFlag.mjRND_SEGMENT], flags[mujoco.mjtRndFlag.mjRND_IDCOLOR]
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 1
        flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
        try:
            rgb = np.empty((self.height, self.width, 3), np.uint8)
            mujoco.mjr_render(self._rect, self._scene, self._ctx)
            mujoco.mjr_readPixels(rgb, None, self._rect, self._ctx)
        finally:
            flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = old_seg
            flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = old_id
        rgb = np.flipud(rgb).astype(np.int32)
        segid = rgb[..., 0] + (rgb[..., 1] << 8) + (rgb[..., 2] << 16)  # segid + 1, 0 = nothing
        n = self._scene.ngeom
        lut = np.full(n + 1, -1, np.int32)
        geoms = self._scene.geoms
        objtype = np.array([geoms[i].objtype for i in range(n)], np.int32)
        objid = np.array([geoms[i].objid for i in range(n)], np.int32)
        segids = np.array([geoms[i].segid for i in range(n)], np.int32)
        ok = (objtype == mujoco.mjtObj.mjOBJ_GEOM) & (segids >= 0)
        lut[segids[ok] + 1] = objid[ok]
        return lut[np.clip(segid, 0, n)]
