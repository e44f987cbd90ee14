"""Optional compiled kernels (numba), chosen at load time.

coarm's per-tick kernels exist twice: as NumPy functions, which are the
reference and always available, and as numba-compiled loops, used when numba
is installed (``pip install 'coarm[fast]'``) and a benchmark shows they earn
their place (``coarm bench`` reports both). Compilation never happens on the
control path: :func:`compile_kernels` is called when a model is loaded or a
controller built, and numba caches the machine code on disk.

The backend is a setting (``"auto"``, ``"numpy"`` or ``"numba"``); the
environment variable ``COARM_BACKEND`` overrides ``"auto"``.
"""

from __future__ import annotations

import os

from .errors import SettingsError

try:  # numba is an optional extra
    import numba as _numba
except ImportError:  # pragma: no cover - exercised where numba is absent
    _numba = None

HAVE_NUMBA = _numba is not None
BACKENDS = ("auto", "numpy", "numba")


def jit(function):
    """numba ``njit`` (cached, no Python objects) when numba is installed, else ``None``.

    Kernels decorated here compile lazily on their first call; call them once
    at load (see the ``warm_up`` functions of the modules that own them).
    """
    if _numba is None:
        return None
    return _numba.njit(cache=True, nogil=True, boundscheck=False)(function)


def resolve_backend(backend="auto"):
    """The backend to use: ``"numba"`` or ``"numpy"``.

    Parameters
    ----------
    backend : {"auto", "numpy", "numba"}
        ``"auto"`` picks numba when installed, unless ``COARM_BACKEND`` says otherwise.

    Raises
    ------
    SettingsError
        Unknown backend, or ``"numba"`` asked for where numba is not installed.
    """
    if backend not in BACKENDS:
        raise SettingsError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "auto":
        backend = os.environ.get("COARM_BACKEND", "auto").strip().lower() or "auto"
        if backend not in BACKENDS:
            raise SettingsError(f"COARM_BACKEND must be one of {', '.join(BACKENDS)}, got {backend!r}")
        if backend == "auto":
            return "numba" if HAVE_NUMBA else "numpy"
    if backend == "numba" and not HAVE_NUMBA:
        raise SettingsError("backend 'numba' needs numba: pip install 'coarm[fast]'")
    return backend
