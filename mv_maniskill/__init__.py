"""mv_maniskill: multi-view, calibration-free robot learning on ManiSkill3.

``import mv_maniskill`` registers the robot and every task with ManiSkill (and so with Gymnasium).
"""

from . import robots, tasks  # noqa: F401  (registration happens on import)
from .interface import CAMERAS
from .tasks import TASKS

__version__ = "0.1.0"
__all__ = ["CAMERAS", "TASKS"]
