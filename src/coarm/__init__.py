"""coarm: semi-autonomous cooperative robot tasks learned from demonstration.

An operator teleoperates the *leader* arm; coarm recognizes from the leader's
recent poses which demonstrated movement is under way and how far along it is
(a hierarchical database of leader motion), and drives the *follower* arm
through the matching demonstrated motion (dynamic movement primitives), in step
with the operator's speed.
"""

from .errors import CoarmError, InputError, ModelFileError, SettingsError

__version__ = "0.1.0"

# everything else is imported on first use: `import coarm` loads no NumPy, so that the `coarm` command can
# settle process-wide settings first (cli.run_console), and the model's side (fit, load, the follower) brings
# the compiled kernels only where they are used, so that reading demonstrations or `coarm --help` stays quick
_LAZY = {
    "ArmTrajectory": "demonstrations", "Demonstration": "demonstrations", "DemonstrationSet": "demonstrations",
    "Task": "demonstrations", "read_demonstrations": "io", "read_leader_stream": "io",
    "write_demonstrations": "io", "fit": "model", "load": "model", "Model": "model", "Settings": "model",
    "Follower": "follower",
}  # fmt: skip


def __getattr__(name):
    import importlib

    if name in _LAZY:
        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    if not name.startswith("_"):
        try:  # a submodule, as `import coarm; coarm.io.read_npz` found it when the package imported it
            return importlib.import_module(f".{name}", __name__)
        except ModuleNotFoundError as e:
            if e.name != f"{__name__}.{name}":
                raise  # the submodule exists but something it imports does not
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
