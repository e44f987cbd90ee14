"""NumPy ``.npz`` archives written byte-for-byte reproducibly and read without pickle.

:func:`numpy.savez` stamps every member with the current time, so two saves of
the same model differ; :func:`write_npz` writes the same ``.npy`` members with a
fixed time stamp and a fixed member order. :func:`read_npz` opens archives with
``allow_pickle=False`` semantics (an object array is refused, never unpickled)
and turns every way a file can be damaged into a :class:`~coarm.errors.ModelFileError`.

The archive is read member by member with :mod:`zipfile` and the ``.npy`` header
checked before any data is read: a member must declare exactly as many bytes
as it holds, so a crafted header cannot make the loader allocate terabytes.
"""

from __future__ import annotations

import contextlib
import lzma
import math
import os
import struct
import zipfile
import zlib

import numpy as np

from ..errors import ModelFileError
from .atomic import atomic_path

_EPOCH = (1980, 1, 1, 0, 0, 0)
_NPY_MAGIC = b"\x93NUMPY"
_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")  # an archive's first member, or an empty archive
_NPY_HEADER_READERS = {
    (1, 0): np.lib.format.read_array_header_1_0,
    (2, 0): np.lib.format.read_array_header_2_0,
}
#: Bytes read from a member at a time.
_PIECE = 1 << 24
# what zipfile, its decompressors and a damaged member raise
_DAMAGE = (
    zipfile.BadZipFile,
    zlib.error,
    lzma.LZMAError,
    EOFError,
    OSError,
    struct.error,
    ValueError,
    KeyError,
    RuntimeError,
    NotImplementedError,
    OverflowError,
    MemoryError,
)


def write_npz(path, arrays, compress=True):
    """Write named arrays to ``path`` atomically and reproducibly.

    Parameters
    ----------
    path : str or os.PathLike
    arrays : dict of str to array-like
        Written in sorted key order, C-ordered. Object arrays are refused.
    compress : bool
        Deflate the members (deterministic at a fixed level).
    """
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with atomic_path(path) as tmp:
        with zipfile.ZipFile(tmp, "w", compression=method, allowZip64=True) as z:
            for key in sorted(arrays):
                # order="C", not ascontiguousarray: that turns a 0-d array into shape (1,)
                value = np.asarray(arrays[key], order="C")
                if value.dtype.hasobject:
                    raise TypeError(f"array {key!r} has dtype object; model files hold plain arrays only")
                info = zipfile.ZipInfo(key + ".npy", date_time=_EPOCH)
                info.compress_type = method
                info.external_attr = 0o644 << 16
                with z.open(info, "w", force_zip64=True) as f:
                    np.lib.format.write_array(f, value, allow_pickle=False)


def read_npz(path, check=None):
    """Read every array of an ``.npz`` archive, refusing pickled content.

    Parameters
    ----------
    path : str or os.PathLike
    check : callable, optional
        ``check(headers)`` with ``headers`` a dict of member name to ``(shape,
        dtype)`` from the ``.npy`` headers, called before any member's data is
        read; it raises :class:`~coarm.errors.ModelFileError` to refuse the
        file (the message gets the path in front).

    Returns
    -------
    dict of str to ndarray
        Writable arrays, by member name without ``.npy``.

    Raises
    ------
    ModelFileError
        Missing or empty file, not a zip archive, truncated or damaged member,
        a member that is not a ``.npy`` array, object arrays, a header that
        declares more (or less) data than the member holds.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise ModelFileError(f"{path}: no such file")
    if os.path.isdir(path):
        raise ModelFileError(f"{path}: is a folder, not a model file")
    try:
        with open(path, "rb") as f:
            head = f.read(8)
    except OSError as e:
        raise ModelFileError(f"{path}: cannot read: {e.strerror}") from None
    if not head:
        raise ModelFileError(f"{path}: is empty, not a coarm model file")
    if head.startswith(_NPY_MAGIC):
        raise ModelFileError(f"{path}: is a single .npy array, not a coarm model archive (.npz)")
    if head.startswith(b"\x80"):
        raise ModelFileError(f"{path}: is a Python pickle, not a coarm model file; coarm never unpickles a model file")
    if not head.startswith(_ZIP_MAGIC):
        raise ModelFileError(f"{path}: not a coarm model file (not a .npz archive)")
    try:
        archive = zipfile.ZipFile(path)
    except _DAMAGE as e:
        raise ModelFileError(f"{path}: not a coarm model file (damaged or truncated archive: {e})") from None
    out = {}
    with archive:
        members = {}
        for info in archive.infolist():
            name = info.filename
            key = name[:-4] if name.endswith(".npy") else name
            if key in members:
                raise ModelFileError(f"{path}: member {key!r} appears twice")
            if not name.endswith(".npy") or not key:
                raise ModelFileError(f"{path}: member {name!r} is not a .npy array")
            members[key] = info
        if check is not None:
            headers = {}
            for key, info in members.items():
                with _damage_as_model_error(path, key):
                    with archive.open(info) as f:
                        shape, _, dtype = _member_header(f, info, f"{path}: member {key!r}")
                headers[key] = (shape, dtype)
            try:
                check(headers)
            except ModelFileError as e:
                raise ModelFileError(f"{path}: {e}") from None
        for key, info in members.items():
            with _damage_as_model_error(path, key):
                out[key] = _read_member(archive, info, f"{path}: member {key!r}")
    return out


@contextlib.contextmanager
def _damage_as_model_error(path, key):
    """Turn a damaged member's low-level error into one :class:`ModelFileError` line."""
    try:
        yield
    except ModelFileError:
        raise
    except _DAMAGE as e:
        raise ModelFileError(f"{path}: member {key!r} is damaged ({_kind(e)}: {e})") from None


def _kind(error):
    """``zlib.error``, ``zipfile.BadZipFile``, ``ValueError``: what went wrong, for a message."""
    cls = type(error)
    return cls.__name__ if cls.__module__ == "builtins" else f"{cls.__module__}.{cls.__name__}"


def _member_header(f, info, where):
    """Read and check a ``.npy`` member's header from the open member ``f``: ``(shape, fortran_order, dtype)``."""

    def bad(why):
        return ModelFileError(f"{where} {why}")

    if f.read(len(_NPY_MAGIC)) != _NPY_MAGIC:
        raise bad("is not a .npy array")
    version = tuple(f.read(2))
    if version not in _NPY_HEADER_READERS:
        raise bad(f"is a .npy array of format version {'.'.join(map(str, version))}, which coarm does not read")
    try:
        shape, fortran_order, dtype = _NPY_HEADER_READERS[version](f)
    except Exception as e:  # numpy's header parser raises ValueError, SyntaxError, TokenError, ...
        raise bad(f"has a damaged .npy header ({_kind(e)}: {e})") from None
    if dtype.hasobject:
        raise bad("holds Python objects; coarm never unpickles a model file")
    if dtype.itemsize == 0 or any(n < 0 for n in shape):
        raise bad(f"declares an impossible array: shape {shape} of {dtype}")
    # check the declared size against the data present before reading (or allocating) anything
    want = math.prod(shape) * dtype.itemsize
    have = info.file_size - f.tell()
    if want != have:
        raise bad(f"declares shape {shape} of {dtype}, {want} bytes, but holds {have} bytes")
    return shape, fortran_order, dtype


def _read_member(archive, info, where):
    """One ``.npy`` member as an array; ``where`` starts every error message."""

    def bad(why):
        return ModelFileError(f"{where} {why}")

    with archive.open(info) as f:
        shape, fortran_order, dtype = _member_header(f, info, where)
        want = math.prod(shape) * dtype.itemsize
        # into one writable buffer, in pieces: the array's own size in memory, not twice or three times it
        data = bytearray(want)
        got = 0
        while got < want:
            piece = f.read(min(_PIECE, want - got))
            if not piece:
                break
            data[got : got + len(piece)] = piece
            got += len(piece)
        if got != want or f.read(1):  # reading to the end also checks the CRC
            raise bad(f"is truncated or damaged: {got} of {want} bytes")
    flat = np.frombuffer(data, dtype=dtype)
    return flat.reshape(shape, order="F" if fortran_order else "C")
