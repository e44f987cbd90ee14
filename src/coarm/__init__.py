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

# the model's side (fit, load, the follower) imports the compiled kernels: loaded on first use, so that
# reading demonstrations or `coarm --help` stays quick
_LAZY = {"fit": "model", "load": "model", "Model": "model", "Settings": "model", "Follower": "follower"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module 'coarm' has no attribute {name!r}")


def __dir__():
    # the lazy names too: tab completion and help(coarm) show the main entry points
    return sorted(set(globals()) | set(__all__))


__all__ = [
    "ArmTrajectory",
    "CoarmError",
    "Demonstration",
    "DemonstrationSet",
    "Follower",
    "InputError",
    "Model",
    "ModelFileError",
    "SettingsError",
    "Settings",
    "Task",
    "fit",
    "load",
    "read_demonstrations",
    "read_leader_stream",
    "write_demonstrations",
]
