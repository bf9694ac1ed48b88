"""``pomona viz``: a dashboard bridge from the robot's zenoh keys to Rerun.

It shows, live: the camera image with the label overlay, the labeled 3D cloud, the apple
spheres with their ids, the robot pose, the planned trajectory, the FSM state and the
attempt records. ``--serve`` serves Rerun's web viewer locally and prints its URL;
``--save FILE.rrd`` writes a recording (read it back with :func:`pomona.viz.rrd.entities`).

Rerun (``rerun-sdk``) is the optional extra ``viz`` (``pip install 'pomona[viz]'``); it is
imported only when this command runs.
"""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    try:
        import rerun  # noqa: F401
    except ImportError:
        print("pomona viz needs Rerun: pip install 'pomona[viz]'  (rerun-sdk)", file=sys.stderr)
        return 2
    from .bridge import main as bridge_main

    return bridge_main(argv)
