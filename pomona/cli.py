"""The one command-line entry point, ``pomona``.

Each subcommand lives in its own module and exposes ``main(argv: list[str]) -> int``.
Modules are imported only when their subcommand runs, so ``pomona --help`` is fast and a
machine without (say) pyrealsense2 or torch can still run every other subcommand.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from dataclasses import dataclass


@dataclass(frozen=True)
class Subcommand:
    name: str
    module: str
    help: str


SUBCOMMANDS: tuple[Subcommand, ...] = (
    Subcommand("demo", "pomona.demo", "harvest a generated orchard scene in the digital twin (the main job)"),
    Subcommand("up", "pomona.launch", "start every service as its own process and show their health"),
    Subcommand("router", "pomona.router", "run a zenoh router in a Python process (for hosts without zenohd)"),
    Subcommand("sim", "pomona.sim.server", "run the orchard digital twin (owns the MuJoCo world)"),
    Subcommand("camera", "pomona.services.camera.service", "run the camera service (drivers: sim, realsense, replay)"),
    Subcommand("perception", "pomona.services.perception.service", "run the perception service (update_scene, apple_pose)"),
    Subcommand("planner", "pomona.services.planner.service", "run the motion-planner service"),
    Subcommand("arm", "pomona.services.arm.service", "run the arm service (drivers: sim, kortex)"),
    Subcommand("orchestrator", "pomona.services.orchestrator.service", "run the harvest state machine"),
    Subcommand("record", "pomona.services.camera.record", "record camera frames to a folder"),
    Subcommand("gallery", "pomona.sim.gallery", "render a gallery of generated scenes (RGB, depth, labels)"),
    Subcommand("dataset", "pomona.services.perception.dataset_cli", "generate or import labeled datasets"),
    Subcommand("train", "pomona.services.perception.train", "train the segmentation model"),
    Subcommand("evaluate", "pomona.services.perception.evaluate", "evaluate a segmentation model on a dataset"),
    Subcommand("soup", "pomona.services.perception.soup", "interpolate two checkpoints in weight space (a model soup)"),
    Subcommand("bench", "pomona.bench.cli", "run a benchmark (codec, camera, perception, planner, harvest)"),
    Subcommand("viz", "pomona.viz", "dashboard bridge: subscribe to the keys and show them in Rerun"),
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pomona",
        description="Pomona: autonomous apple harvesting on a Kinova Gen3 Lite, over zenoh.",
    )
    sub = parser.add_subparsers(dest="command", metavar="<command>")
    for cmd in SUBCOMMANDS:
        # Arguments after the subcommand are parsed by the subcommand's own module.
        sub.add_parser(cmd.name, help=cmd.help, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if not argv or argv[0] in ("-h", "--help"):
        parser.print_help()
        return 0
    by_name = {c.name: c for c in SUBCOMMANDS}
    name, rest = argv[0], argv[1:]
    if name not in by_name:
        parser.error(f"unknown command {name!r}; expected one of: {', '.join(by_name)}")
    module = importlib.import_module(by_name[name].module)
    result = module.main(rest)
    return int(result or 0)


if __name__ == "__main__":
    raise SystemExit(main())
