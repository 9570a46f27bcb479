"""mobilevla: MobileVLA-R1 2.0, reasoning-conditioned vision-language-action control for mobile robots.

Data flow: ``sim`` -> ``tasks`` -> ``data`` -> ``model`` -> ``train`` -> ``eval`` -> ``deploy``.
Importing the package is cheap (numpy only); heavy modules (torch, mujoco) load on use.
"""

__version__ = "0.1.0"

from .types import BehaviorVocab, CameraIntrinsics, NavCommand, Observation, Pose2D, TaskAction, VelocityLimits

__all__ = ["__version__", "BehaviorVocab", "CameraIntrinsics", "NavCommand", "Observation", "Pose2D", "TaskAction", "VelocityLimits"]
