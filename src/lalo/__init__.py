"""lalo: load-aware humanoid locomotion (MuJoCo Warp + rsl-rl).

Public API::

    import lalo
    robot = lalo.load_robot("tiangong2pro")
"""
from lalo.robot import Robot, RobotConfigError, load_robot

__all__ = ["Robot", "RobotConfigError", "load_robot"]
__version__ = "0.1.0"
