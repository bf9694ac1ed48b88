"""The orchard digital twin: scenes, the MuJoCo world, rendering, judging, and the ``pomona sim`` server.

MuJoCo picks its GL backend when it is first imported, so the twin defaults ``MUJOCO_GL``
to ``osmesa`` (software offscreen, no display) here, before any submodule imports mujoco.
Set ``MUJOCO_GL=egl`` yourself for a GPU.
"""

import os as _os

_os.environ.setdefault("MUJOCO_GL", "osmesa")
if _os.environ["MUJOCO_GL"] == "osmesa":
    _os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
