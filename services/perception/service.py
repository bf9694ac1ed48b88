"""``pomona perception``: the scene update (the thesis's INIT step) and the apple queue, over zenoh.

    pomona perception [--mode model|oracle] [--weights P] [--device cpu|cuda] [--robot-id ID]
                      [--backend auto|torch|onnx] [--threads N]

* ``ks.perception_update_scene`` (``SceneUpdateRequest`` -> ``SceneUpdateSummary``): captures a
  fresh frame (``ks.camera_capture`` with ``not_before_ns`` = now), segments it (the model, or the
  twin's ground truth in ``--mode oracle``), builds masks, clouds and apples (``pipeline.py``),
  publishes them and replies with the summary and its per-stage ``timings_ms`` (capture,
  inference, masks, deprojection, apples, publish, total, total_excl_capture). It runs on a
  worker thread, never on zenoh's.
* published (latched: a late subscriber can fetch the last value with ``fetch_latest``):
  ``ks.perception_cloud(<class>)`` for all five classes (``LabeledPointCloud`` in world,
  voxel-downsampled; the background one is empty unless ``--background-cloud``),
  ``ks.perception_apples`` (``AppleList``, queue order), ``ks.perception_labels`` (``LabelImage``,
  subsampled) and ``ks.perception_summary``.
* ``ks.perception_apple_pose`` (``ApplePoseRequest`` -> ``ApplePoseReply``) pops the next apple
  (default nearest first); ``message`` says how many are left. Empty: ``success=False``,
  ``"No apples in the queue"``, ``remaining=0``.
* Errors: a frame that cannot be used (wrong sizes, all-zero depth, NaN, no camera pose) is
  answered with ``ErrorReply(code="bad_frame")``; no camera answer with ``code="unavailable"``
  or ``"timeout"``. Each failed update also publishes a ``success=False`` summary with the
  reason and empties the queue (so ``apple_pose`` never serves apples of an older scene). The
  service keeps serving.
* runs under ``common/service.run_service``: the liveliness token ``ks.health("perception")``
  is declared once everything is up; SIGTERM/SIGINT undeclares everything and closes the session.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh
from pomona.common.codec import MessageError
from pomona.common.keys import KeySpace
from pomona.common.messages import (
    AppleList,
    ApplePoseReply,
    ApplePoseRequest,
    CaptureRequest,
    LabeledPointCloud,
    LabelImage,
    PixelClass,
    RgbdFrame,
    SceneUpdateRequest,
    SceneUpdateSummary,
)
from pomona.common.service import run_service, service_parser
from pomona.common.transport import (
    LatchedPublisher,
    QueryTimeout,
    RemoteError,
    ServiceError,
    TransportError,
    query,
    serve,
)
from pomona.services.perception import apples as ap
from pomona.services.perception import sphere_kernel
from pomona.services.perception.backends import BACKENDS
from pomona.services.perception.depth_grouping import add_arguments as add_depth_grouping_arguments
from pomona.services.perception.depth_grouping import config_from_args as depth_grouping_config
from pomona.services.perception.masks import Segmentation, as_segmentation
from pomona.services.perception.oracle import (
    FRAME_SOURCES,
    ORACLE,
    OracleError,
    OracleLabels,
    segmentation_from_render,
)
from pomona.services.perception.pipeline import (
    BadFrameError,
    PerceptionConfig,
    SceneUpdate,
    camera_to_tool_transform,
    run_scene_update,
)

log = logging.getLogger("pomona.perception")

SERVICE = "perception"
MODES = ("model", ORACLE)
NO_APPLES = "No apples in the queue"


class UpdateFailed(ServiceError):  # noqa: N818 (reads as an event, like the thesis's "update failed")
    """A scene update that could not complete; ``code`` as in ErrorReply, ``stage`` where it failed."""

    def __init__(self, message: str, code: str, stage: str) -> None:
        self.stage = stage
        super().__init__(message, code)


@dataclass
class Captured:
    frame: RgbdFrame
    segmentation: Segmentation | None  # set when the capture itself carried labels (oracle, frame source sim)


class PerceptionService:
    """The zenoh shell around :func:`run_scene_update` and the :class:`AppleQueue`."""

    def __init__(self, session: zenoh.Session, keyspace: KeySpace, *, mode: str = "model",
                 segment: Callable[[RgbdFrame], Segmentation] | None = None, config: PerceptionConfig | None = None,
                 capture_timeout_s: float = 5.0, oracle_frame_source: str = "camera") -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if oracle_frame_source not in FRAME_SOURCES:
            raise ValueError(f"oracle_frame_source must be one of {FRAME_SOURCES}, got {oracle_frame_source!r}")
        self.session = session
        self.ks = keyspace
        self.mode = mode
        self.config = config or PerceptionConfig()
        self.capture_timeout_s = capture_timeout_s
        self.oracle_frame_source = oracle_frame_source
        self._oracle = OracleLabels(session, keyspace) if mode == ORACLE else None
        if mode == "model" and segment is None:
            raise ValueError("model mode needs a segment function (e.g. Segmenter(...).infer)")
        self._segment = segment
        self.queue = ap.AppleQueue(self.config.queue_order)
        self._seq = 0
        self._seq_lock = threading.Lock()
        self._objs: list[Any] = []
        self._cloud_pubs: dict[PixelClass, LatchedPublisher[LabeledPointCloud]] = {}

    # ---------------------------------------------------------------- lifecycle

    def start(self) -> None:
        s, ks = self.session, self.ks
        camera_to_tool_transform()  # builds the robot model once, before the first update
        sphere_kernel.warm_up()  # compiles (or loads) the sphere fit's kernel, before the first update
        for cls in PixelClass:  # every class, every update (empty when left out of cloud_classes)
            self._cloud_pubs[cls] = LatchedPublisher(s, ks.perception_cloud(cls), LabeledPointCloud)
        self._apples_pub = LatchedPublisher(s, ks.perception_apples, AppleList)
        self._labels_pub = LatchedPublisher(s, ks.perception_labels, LabelImage)
        self._summary_pub = LatchedPublisher(s, ks.perception_summary, SceneUpdateSummary)
        self._objs += [*self._cloud_pubs.values(), self._apples_pub, self._labels_pub, self._summary_pub]
        self._objs.append(serve(s, ks.perception_update_scene, SceneUpdateRequest, self.update_scene,
                                threaded=True, max_workers=1, max_pending=4))
        self._objs.append(serve(s, ks.perception_apple_pose, ApplePoseRequest, self.apple_pose))
        # the liveliness token ks.health("perception") is declared by run_service once this is up

    def close(self) -> None:
        for obj in reversed(self._objs):
            obj.undeclare()
        self._objs.clear()

    # ---------------------------------------------------------------- handlers

    def apple_pose(self, _req: ApplePoseRequest) -> ApplePoseReply:
        apple, remaining = self.queue.pop()
        if apple is None:
            return ApplePoseReply(success=False, message=NO_APPLES, remaining=0)
        return ApplePoseReply(success=True, message=f"{remaining} apples left in the queue", remaining=remaining,
                              apple=apple)

    def _next_seq(self) -> int:
        with self._seq_lock:
            self._seq += 1
            return self._seq

    def update_scene(self, req: SceneUpdateRequest) -> SceneUpdateSummary:
        seq = self._next_seq()
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        try:
            captured = self._capture()
            t1 = time.perf_counter()
            timings["capture"] = 1e3 * (t1 - t0)
            seg = captured.segmentation if captured.segmentation is not None else self._infer(captured.frame, timings)
            t2 = time.perf_counter()
            timings["inference"] = 1e3 * (t2 - t1)
            try:
                result = run_scene_update(captured.frame, seg, self.config,
                                          detection_method_label=f"{ORACLE}+{self.config.method}"
                                          if self.mode == ORACLE else None)
            except BadFrameError as exc:
                raise UpdateFailed(f"bad frame: {exc}", "bad_frame", "pipeline") from exc
        except UpdateFailed as exc:
            self.queue.replace([])
            timings["total"] = 1e3 * (time.perf_counter() - t0)
            log.warning("update_scene %s failed at %s: %s", req.request_id or seq, exc.stage, exc)
            self._summary_pub.put(SceneUpdateSummary(stamp_ns=time.time_ns(), seq=seq, success=False,
                                                     message=f"{exc.code}: {exc}", timings_ms=timings, mode=self.mode))
            raise
        timings.update(result.timings_ms)
        t3 = time.perf_counter()
        self.queue.replace(result.detections)
        self._publish(result, req.run_id)
        t4 = time.perf_counter()
        timings["publish"] = 1e3 * (t4 - t3)
        timings["total"] = 1e3 * (t4 - t0)
        timings["total_excl_capture"] = timings["total"] - timings["capture"]
        summary = SceneUpdateSummary(
            stamp_ns=result.stamp_ns, seq=seq, success=True,
            message=f"{len(result.detections)} apples" + (f", {len(result.skipped_apples)} skipped"
                                                          if result.skipped_apples else ""),
            frame_seq=result.frame_seq, n_apples=len(result.detections), points_per_class=result.points_per_class(),
            timings_ms={k: round(v, 3) for k, v in timings.items()}, mode=self.mode)
        self._summary_pub.put(summary)
        return summary

    # ---------------------------------------------------------------- stages

    def _capture(self) -> Captured:
        if self.mode == ORACLE and self.oracle_frame_source == "sim":
            assert self._oracle is not None
            try:
                reply = self._oracle.render()
            except (TransportError, MessageError) as exc:
                raise UpdateFailed(f"oracle render from the twin failed: {exc}", _code(exc), "capture") from exc
            try:
                return Captured(reply.frame, segmentation_from_render(reply))
            except OracleError as exc:
                raise UpdateFailed(str(exc), "unavailable", "capture") from exc
        request = CaptureRequest(not_before_ns=time.time_ns(), timeout_s=self.capture_timeout_s)
        try:
            frame = query(self.session, self.ks.camera_capture, request, RgbdFrame, self.capture_timeout_s + 1.0)
        except MessageError as exc:  # the camera's reply is not a valid frame (sizes, NaN, ...)
            raise UpdateFailed(f"bad frame from the camera: {exc}", "bad_frame", "capture") from exc
        except TransportError as exc:
            raise UpdateFailed(f"no frame from the camera: {exc}", _code(exc), "capture") from exc
        return Captured(frame, None)

    def _infer(self, frame: RgbdFrame, timings: dict[str, float]) -> Segmentation:
        if self.mode == ORACLE:
            assert self._oracle is not None
            try:
                return self._oracle.segment(frame)
            except (TransportError, MessageError) as exc:
                raise UpdateFailed(f"oracle labels from the twin failed: {exc}", _code(exc), "inference") from exc
            except OracleError as exc:
                raise UpdateFailed(str(exc), "unavailable", "inference") from exc
        assert self._segment is not None
        try:
            return self._segment(frame)
        except ValueError as exc:  # the model's InferenceError: bad image
            raise UpdateFailed(f"bad frame for the model: {exc}", "bad_frame", "inference") from exc

    def _publish(self, result: SceneUpdate, run_id: str = "") -> None:
        for cls, pub in self._cloud_pubs.items():
            if cls in result.clouds_world:  # tagged with the run: a new run resets the planner's fused map
                pub.put(dataclasses.replace(result.clouds_world[cls], run_id=run_id))
        self._apples_pub.put(AppleList(stamp_ns=result.stamp_ns, seq=result.frame_seq, apples=result.detections))
        self._labels_pub.put(result.labels)


def _code(exc: Exception) -> str:
    if isinstance(exc, QueryTimeout):
        return "timeout"
    if isinstance(exc, RemoteError):
        return exc.code
    if isinstance(exc, MessageError):
        return "bad_frame"
    return "unavailable"


# --------------------------------------------------------------------------- the model

def model_segmenter(weights: str | None, device: str, thresholds: dict[str, float] | None = None,
                    num_threads: int | None = None, backend: str = "auto") -> Callable[[RgbdFrame], Segmentation]:
    """``frame -> Segmentation`` with the segmentation model (``infer.Segmenter``)."""
    from pomona.services.perception.infer import Segmenter

    seg = Segmenter(weights, device=device, thresholds=thresholds, num_threads=num_threads, backend=backend)
    log.info("model %s (sha256 %s), %s on %s", seg.weights_path, seg.sha256[:12], seg.backend, device)

    def segment(frame: RgbdFrame) -> Segmentation:
        return as_segmentation(seg.infer(frame.color), source="model")

    return segment


# --------------------------------------------------------------------------- command line

def _thresholds(items: list[str] | None) -> dict[str, float] | None:
    if not items:
        return None
    out: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--threshold takes CLASS=VALUE (e.g. apple=0.5), got {item!r}")
        out[name] = float(value)
    return out


def plausibility_check_on(mode: str, flag: bool | None) -> bool:
    """Whether implausible apple fits are kept out of the queue: as asked, else on with the model and
    off in oracle mode (exact labels: the check guards against segmentation errors)."""
    return flag if flag is not None else mode == "model"


def build_parser() -> argparse.ArgumentParser:
    p = service_parser(SERVICE, __doc__.split("\n\n")[0])
    p.add_argument("--mode", choices=MODES, default="model",
                   help="model: the segmentation network; oracle: the twin's ground-truth labels (testing only)")
    p.add_argument("--weights", help="model weights (.pt); default: the shipped models/pomona_segnet.pt")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--threads", type=int, default=1,
                   help="CPU threads for inference (default 1: on a busy 2-core machine more threads are slower)")
    p.add_argument("--backend", choices=BACKENDS, default="auto",
                   help="inference backend: torch (CPU or CUDA), onnx (onnxruntime, CPU) or auto "
                        "(onnx on CPU when onnxruntime is installed, else torch)")
    p.add_argument("--threshold", action="append", metavar="CLASS=P",
                   help="per-class confidence threshold (repeatable); thesis defaults apple=0.5 branch=0.33 "
                        "metal_wire=0.1 background=0.1")
    p.add_argument("--method", choices=ap.METHODS, default=ap.ROBUST, help="apple centre/radius estimate to queue")
    p.add_argument("--queue-order", choices=ap.QUEUE_ORDERS, default="nearest")
    p.add_argument("--erosion-px", type=int, default=PerceptionConfig.apple_erosion_px,
                   help="apple mask erosion in pixels")
    p.add_argument("--voxel-m", type=float, default=PerceptionConfig.voxel_m, help="cloud voxel size (0 = none)")
    p.add_argument("--hard-shadow-m", type=float, default=PerceptionConfig.hard_shadow_m,
                   help="extrude each branch point this far behind its visible surface, along the ray (0 = off)")
    p.add_argument("--background-cloud", action="store_true", help="also build and publish the background cloud")
    pl = ap.PlausibilityConfig()
    p.add_argument("--plausibility", action=argparse.BooleanOptionalAction, default=None,
                   help="keep implausible apple fits out of the queue (default: on with the model; off in oracle "
                   "mode, whose masks are the twin's exact labels: the check guards against segmentation errors "
                   "and would drop true, partly hidden apples)")
    p.add_argument("--plausible-min-points", type=int, default=pl.min_points,
                   help="valid-depth points an apple needs to be queued")
    p.add_argument("--plausible-min-confidence", type=float, default=pl.min_confidence,
                   help="detection confidence an apple needs to be queued")
    p.add_argument("--plausible-max-rms-mm", type=float, default=1e3 * pl.max_rms_m,
                   help="largest sphere-fit RMS residual (mm) of a queued apple")
    add_depth_grouping_arguments(p)  # never in oracle mode, whose instances are exact
    p.add_argument("--oracle-frame", choices=FRAME_SOURCES, default="camera",
                   help="oracle mode: take the frame from the camera service (default) or the twin's render")
    p.add_argument("--capture-timeout", type=float, default=5.0, help="seconds to wait for the camera's frame")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    classes: tuple[PixelClass, ...] = (PixelClass.LEAVES, PixelClass.APPLE, PixelClass.BRANCH, PixelClass.METAL_WIRE)
    if args.background_cloud:
        classes = (*classes, PixelClass.BACKGROUND)
    try:
        check = plausibility_check_on(args.mode, args.plausibility)
        plausibility = ap.PlausibilityConfig(enabled=check, min_points=args.plausible_min_points,
                                             min_confidence=args.plausible_min_confidence,
                                             max_rms_m=1e-3 * args.plausible_max_rms_mm)
        config = PerceptionConfig(apple_erosion_px=args.erosion_px, voxel_m=args.voxel_m, method=args.method,
                                  queue_order=args.queue_order, cloud_classes=classes, plausibility=plausibility,
                                  hard_shadow_m=args.hard_shadow_m,
                                  depth_grouping=depth_grouping_config(args))
    except ValueError as exc:
        parser.error(str(exc))
    segment = None
    if args.mode == "model":
        try:
            segment = model_segmenter(args.weights, args.device, _thresholds(args.threshold), args.threads,
                                      args.backend)
        except (FileNotFoundError, ValueError) as exc:
            log.error("cannot load the segmentation model: %s (use --mode oracle with the twin to run without it)",
                      exc)
            return 2

    def build(session: zenoh.Session, ks: KeySpace) -> list[PerceptionService]:
        service = PerceptionService(session, ks, mode=args.mode, segment=segment, config=config,
                                    capture_timeout_s=args.capture_timeout, oracle_frame_source=args.oracle_frame)
        service.start()
        log.info("perception (mode %s) serving %s and %s", args.mode, ks.perception_update_scene,
                 ks.perception_apple_pose)
        return [service]

    return run_service(SERVICE, build, argv, parser=parser)
