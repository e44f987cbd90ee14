"""coarm: semi-autonomous cooperative robot tasks learned from demonstration.

An operator teleoperates the *leader* arm; coarm recognizes from the leader's
recent poses which demonstrated movement is under way and how far along it is
(a hierarchical database of leader motion), and drives the *follower* arm
through the matching demonstrated motion (dynamic movement primitives), in step
with the operator's speed.
"""

from .demonstrations import ArmTrajectory, Demonstration, DemonstrationSet, Task
from .errors import CoarmError, InputError, ModelFileError, SettingsError
from .io import read_demonstrations, read_leader_stream, write_demonstrations

__version__ = "0.1.0"

__all__ = [
    "ArmTrajectory",
    "CoarmError",
    "Demonstration",
    "DemonstrationSet",
    "InputError",
    "ModelFileError",
    "SettingsError",
    "Task",
    "read_demonstrations",
    "read_leader_stream",
    "write_demonstrations",
]
