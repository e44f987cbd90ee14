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

import contextlib
import os
import sys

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


#: The module numba imports, once per process, to learn whether ``np.dot`` and ``np.linalg``
#: can be compiled (they call SciPy's BLAS); importing it imports all of ``scipy.linalg``.
_BLAS_PROBE = "scipy.linalg.cython_blas"


@contextlib.contextmanager
def without_blas_probe():
    """Load numba's registries, if this process has not yet, without its BLAS probe.

    numba imports its NumPy implementations on the first call of any compiled
    function, and on that import checks for a BLAS by importing SciPy's
    (``scipy.linalg``: about 0.13 s, a tenth of what ``coarm follow`` takes on
    a 22 s stream). coarm's kernels use no BLAS, so a process that runs only
    them can skip the check: inside this block the probe's module is marked
    absent, so numba registers everything but ``np.dot`` and ``np.linalg``
    (for the rest of the process); the mark is removed on exit, so SciPy
    imports as usual afterwards. Only ``coarm follow`` uses this, and only in a
    process of its own (:func:`coarm.cli.console`), around its first kernel
    call: in a program that imports coarm, or calls :func:`coarm.cli.main`,
    numba is left as it is.
    """
    hide = _numba is not None and "numba.np.arraymath" not in sys.modules and _BLAS_PROBE not in sys.modules
    if hide:
        sys.modules[_BLAS_PROBE] = None  # an import of a None entry raises ImportError at once
    try:
        yield
    finally:
        if hide and _BLAS_PROBE in sys.modules and sys.modules[_BLAS_PROBE] is None:
            del sys.modules[_BLAS_PROBE]
