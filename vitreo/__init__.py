"""vitreo: robot learning for vitreoretinal micro-surgery.

MuJoCo environments of eye-surgery robots with a remote centre of motion (RCM) at the scleral incision,
analytic RCM experts, LeRobot datasets and an evaluation against the analytic baseline.
"""

import os

# Off-screen rendering on the CPU; must be set before mujoco creates a GL context.
os.environ.setdefault("MUJOCO_GL", "egl")
# The SVT-AV1 encoder LeRobot uses for videos prints its whole configuration per episode at level 3.
os.environ.setdefault("SVT_LOG", "1")

from vitreo import envs  # noqa: E402  (registers the gymnasium ids)

__version__ = "0.1.0"
__all__ = ["envs", "__version__"]
