"""NumPy ``.npz`` archives written byte-for-byte reproducibly and read without pickle.

:func:`numpy.savez` stamps every member with the current time, so two saves of
the same model differ; :func:`write_npz` writes the same ``.npy`` members with a
fixed time stamp and a fixed member order. :func:`read_npz` opens archives with
``allow_pickle=False`` (an object array is refused, never unpickled) and turns
every way a file can be damaged into a :class:`~coarm.errors.ModelFileError`.
"""

from __future__ import annotations

import os
import zipfile

import numpy as np

from ..errors import ModelFileError
from .atomic import atomic_path

_EPOCH = (1980, 1, 1, 0, 0, 0)


def write_npz(path, arrays, compress=True):
    """Write named arrays to ``path`` atomically and reproducibly.

    Parameters
    ----------
    path : str or os.PathLike
    arrays : dict of str to array-like
        Written in sorted key order. Object arrays are refused.
    compress : bool
        Deflate the members (deterministic at a fixed level).
    """
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with atomic_path(path) as tmp:
        with zipfile.ZipFile(tmp, "w", compression=method, allowZip64=True) as z:
            for key in sorted(arrays):
                value = np.asarray(arrays[key])
                if value.dtype.hasobject:
                    raise TypeError(f"array {key!r} has dtype object; model files hold plain arrays only")
                info = zipfile.ZipInfo(key + ".npy", date_time=_EPOCH)
                info.compress_type = method
                info.external_attr = 0o644 << 16
                with z.open(info, "w", force_zip64=True) as f:
                    np.lib.format.write_array(f, np.ascontiguousarray(value), allow_pickle=False)


def read_npz(path):
    """Read every array of an ``.npz`` archive, refusing pickled content.

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    dict of str to ndarray

    Raises
    ------
    ModelFileError
        Missing file, not a zip archive, truncated or damaged member, object array.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise ModelFileError(f"{path}: no such file")
    if os.path.isdir(path):
        raise ModelFileError(f"{path}: is a folder, not a model file")
    try:
        with np.load(path, allow_pickle=False) as data:
            if not hasattr(data, "files"):
                raise ModelFileError(f"{path}: is a single .npy array, not a coarm model archive")
            out = {}
            for key in data.files:
                try:
                    out[key] = data[key]
                except ValueError as e:
                    if "pickle" in str(e).lower() or "object" in str(e).lower():
                        raise ModelFileError(
                            f"{path}: member {key!r} holds Python objects; coarm never unpickles a model file"
                        ) from None
                    raise ModelFileError(f"{path}: member {key!r} is damaged ({e})") from None
            return out
    except ModelFileError:
        raise
    except (zipfile.BadZipFile, EOFError) as e:
        raise ModelFileError(f"{path}: not a coarm model file (damaged or truncated archive: {e})") from None
    except ValueError as e:
        raise ModelFileError(f"{path}: not a coarm model file ({e})") from None
    except (OSError, KeyError, RuntimeError, TypeError, NotImplementedError, OverflowError, MemoryError) as e:
        raise ModelFileError(f"{path}: not a coarm model file ({type(e).__name__}: {e})") from None
