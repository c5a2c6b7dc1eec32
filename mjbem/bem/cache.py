"""On-disk cache of precomputed operators, keyed by a hash of what they depend on.

Layout: one directory per entry, ``cache_dir() / key``, holding one plain ``.npy`` file per
array (so that ``np.load(..., mmap_mode="r")`` can memory-map it and several processes share one
copy through the page cache) and a ``manifest.json`` with the caller's metadata and, per file,
its byte size and sha256.

Writes are atomic: an entry is written into a hidden temporary directory beside the entries,
every file is fsync'ed, and the directory is renamed into place in one step. Concurrent writers
of the same key race on that rename; the loser discards its copy. A crash leaves at most a
hidden ``.tmp-*`` directory, which :func:`load` never reads and :func:`store` sweeps later.

Reads verify every file against the manifest. Anything wrong (missing file, size or checksum
mismatch, unreadable manifest or array) emits a :class:`CacheWarning` naming the problem and the
path, deletes the entry and returns ``None``: the caller recomputes; corrupt data is never
returned.
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
import re
import shutil
import tempfile
import time
import uuid
import warnings

import numpy as np

__all__ = ["CacheWarning", "cache_dir", "cache_key", "store", "load", "FORMAT_VERSION"]

#: Version of the on-disk layout; entries written with another version are treated as absent.
FORMAT_VERSION = 1

#: Environment variable that overrides the cache directory.
ENV_CACHE_DIR = "MJBEM_CACHE_DIR"

#: Temporary directories older than this (s) are left over from a crash and are removed.
STALE_TEMP_AGE = 3600.0

#: Read size when checksumming a file (bytes).
_CHUNK = 1 << 22

_MANIFEST = "manifest.json"
_TMP_PREFIX = ".tmp-"
_TRASH_PREFIX = ".trash-"
_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,127}$")


class CacheWarning(UserWarning):
    """A cache entry was unusable (corrupt, truncated, unreadable) and has been discarded."""


def cache_dir() -> pathlib.Path:
    """Directory of the operator cache (not created here).

    Returns
    -------
    path : pathlib.Path
        ``$MJBEM_CACHE_DIR`` if set and non-empty, else ``$XDG_CACHE_HOME/mjbem``, else
        ``~/.cache/mjbem``.
    """
    override = os.environ.get(ENV_CACHE_DIR)
    if override:
        return pathlib.Path(override).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    if xdg:
        return pathlib.Path(xdg).expanduser() / "mjbem"
    return pathlib.Path.home() / ".cache" / "mjbem"


# --------------------------------------------------------------------------------------------
# keys
# --------------------------------------------------------------------------------------------


def _feed(h, part) -> None:
    """Feed one part to the hash: a type tag, then a length-prefixed canonical payload."""

    def put(tag: bytes, payload: bytes) -> None:
        h.update(tag)
        h.update(len(payload).to_bytes(8, "little"))
        h.update(payload)

    if isinstance(part, np.ndarray):
        if part.dtype.hasobject:
            raise TypeError("cache_key cannot hash object arrays")
        arr = np.ascontiguousarray(part)
        put(b"A", f"{arr.dtype.str}|{arr.shape}".encode())
        put(b"D", arr.tobytes())
    elif isinstance(part, (bool, np.bool_)):
        put(b"b", b"1" if part else b"0")
    elif isinstance(part, (int, np.integer)):
        put(b"i", str(int(part)).encode())
    elif isinstance(part, (float, np.floating)):
        put(b"f", repr(float(part)).encode())
    elif isinstance(part, str):
        put(b"s", part.encode("utf-8"))
    elif isinstance(part, bytes):
        put(b"y", part)
    elif part is None:
        put(b"n", b"")
    elif isinstance(part, (tuple, list)):
        put(b"t", str(len(part)).encode())
        for item in part:
            _feed(h, item)
    else:
        raise TypeError(
            f"cache_key accepts numpy arrays, bool, int, float, str, bytes, None and tuples/lists "
            f"of them; got {type(part).__name__}"
        )


def cache_key(*parts) -> str:
    """Hash what a cached result depends on.

    Parameters
    ----------
    *parts : numpy arrays, bool, int, float, str, bytes, None, or tuples/lists of them
        Arrays are hashed by dtype (with byte order), shape and C-order bytes; floats by
        ``repr`` (exact); order matters and parts are length-prefixed, so ``("ab", "c")`` and
        ``("a", "bc")`` differ.

    Returns
    -------
    key : str
        64 hex digits (sha256).
    """
    h = hashlib.sha256(b"mjbem-cache-key\0")
    for part in parts:
        _feed(h, part)
    return h.hexdigest()


def _check_name(kind: str, name: str) -> None:
    if not isinstance(name, str) or not _NAME.match(name) or name.startswith("."):
        raise ValueError(
            f"cache {kind} must be 1-128 characters of letters, digits, '_', '.', '-' and not "
            f"start with '.'; got {name!r}"
        )


# --------------------------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------------------------


class _HashingWriter:
    """File-like object that writes to ``fh`` and hashes and counts what passes."""

    def __init__(self, fh):
        self.fh = fh
        self.sha = hashlib.sha256()
        self.size = 0

    def write(self, data) -> int:
        view = memoryview(data).cast("B")
        self.sha.update(view)
        self.size += view.nbytes
        return self.fh.write(view)


def _fsync_dir(path: pathlib.Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # e.g. platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _sweep_stale(root: pathlib.Path) -> None:
    """Remove temporary and trash directories left behind by crashed processes."""
    now = time.time()
    try:
        entries = list(os.scandir(root))
    except OSError:
        return
    for entry in entries:
        if entry.name.startswith((_TMP_PREFIX, _TRASH_PREFIX)):
            try:
                if now - entry.stat(follow_symlinks=False).st_mtime > STALE_TEMP_AGE:
                    shutil.rmtree(entry.path, ignore_errors=True)
            except OSError:
                pass


def store(key: str, arrays: dict[str, np.ndarray], meta: dict) -> pathlib.Path:
    """Write a cache entry atomically.

    Parameters
    ----------
    key : str
        Entry name, normally from :func:`cache_key`.
    arrays : dict of str to ndarray
        Arrays to store, one ``<name>.npy`` file each (no object dtypes).
    meta : dict
        JSON-serializable metadata, returned by :func:`load` (tuples come back as lists).

    Returns
    -------
    path : pathlib.Path
        Directory of the entry. If another process stored the same key first, its entry is
        kept and this one discarded.
    """
    _check_name("key", key)
    for name in arrays:
        _check_name("array name", name)
    meta_text = json.dumps(meta)  # fail early, before touching the disk, if not serializable
    root = cache_dir()
    root.mkdir(parents=True, exist_ok=True)
    _sweep_stale(root)
    final = root / key
    tmp = pathlib.Path(tempfile.mkdtemp(prefix=f"{_TMP_PREFIX}{key[:16]}-", dir=root))
    try:
        files = {}
        for name, array in arrays.items():
            array = np.asarray(array)
            if array.dtype.hasobject:
                raise TypeError(f"cache cannot store object array {name!r}")
            fname = f"{name}.npy"
            with open(tmp / fname, "wb") as fh:
                writer = _HashingWriter(fh)
                np.lib.format.write_array(writer, np.ascontiguousarray(array), allow_pickle=False)
                fh.flush()
                os.fsync(fh.fileno())
            files[name] = {
                "file": fname,
                "bytes": writer.size,
                "sha256": writer.sha.hexdigest(),
                "dtype": array.dtype.str,
                "shape": list(array.shape),
            }
        manifest = {
            "format": FORMAT_VERSION,
            "key": key,
            "created": time.time(),
            "files": files,
            "meta": json.loads(meta_text),
        }
        with open(tmp / _MANIFEST, "w", encoding="utf-8") as fh:
            json.dump(manifest, fh, indent=1)
            fh.flush()
            os.fsync(fh.fileno())
        _fsync_dir(tmp)
        try:
            os.replace(tmp, final)
        except OSError:
            if not final.exists():
                raise
            shutil.rmtree(tmp, ignore_errors=True)  # lost the race: keep the winner's entry
            return final
        _fsync_dir(root)
        return final
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


# --------------------------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------------------------


class _Broken(Exception):
    pass


def _file_sha256(path: pathlib.Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def _discard(path: pathlib.Path, reason: str) -> None:
    warnings.warn(
        f"mjbem cache entry {path} is unusable ({reason}); it has been deleted and will be recomputed",
        CacheWarning,
        stacklevel=3,
    )
    trash = path.parent / f"{_TRASH_PREFIX}{uuid.uuid4().hex}"
    try:
        os.replace(path, trash)  # vanish in one step, then delete at leisure
    except OSError:
        trash = path
    if trash.is_dir():
        shutil.rmtree(trash, ignore_errors=True)
    else:
        try:
            trash.unlink()
        except OSError:
            pass


def _read_manifest(path: pathlib.Path) -> dict:
    mpath = path / _MANIFEST
    try:
        with open(mpath, encoding="utf-8") as fh:
            manifest = json.load(fh)
    except FileNotFoundError:
        raise _Broken(f"missing manifest {mpath}") from None
    except (OSError, ValueError) as exc:
        raise _Broken(f"unreadable manifest {mpath}: {exc}") from None
    if (
        not isinstance(manifest, dict)
        or not isinstance(manifest.get("files"), dict)
        or "meta" not in manifest
        or manifest.get("format") != FORMAT_VERSION
    ):
        raise _Broken(f"manifest {mpath} has an unexpected structure or format version")
    return manifest


def _read_array(path: pathlib.Path, name: str, info, mmap: bool) -> np.ndarray:
    try:
        fpath = path / info["file"]
        size, digest = int(info["bytes"]), str(info["sha256"])
        dtype, shape = np.dtype(info["dtype"]), tuple(info["shape"])
        _check_name("file", info["file"])
    except (KeyError, TypeError, ValueError) as exc:
        raise _Broken(f"manifest entry for array {name!r} is malformed: {exc!r}") from None
    try:
        actual = fpath.stat().st_size
    except OSError:
        raise _Broken(f"missing file {fpath}") from None
    if actual != size:
        raise _Broken(f"file {fpath} has {actual} bytes, manifest says {size} (truncated?)")
    if _file_sha256(fpath) != digest:
        raise _Broken(f"checksum mismatch in {fpath}")
    try:
        array = np.load(fpath, mmap_mode="r" if mmap else None, allow_pickle=False)
    except Exception as exc:  # noqa: BLE001 - any failure to parse means a broken entry
        raise _Broken(f"cannot read {fpath}: {exc}") from None
    if array.dtype != dtype or array.shape != shape:
        raise _Broken(f"{fpath} holds {array.dtype}{array.shape}, manifest says {dtype}{shape}")
    return array


def load(key: str, mmap: bool = False) -> tuple[dict[str, np.ndarray], dict] | None:
    """Read a cache entry, verifying every file.

    Parameters
    ----------
    key : str
        Entry name, as given to :func:`store`.
    mmap : bool
        If True, return read-only memory-mapped arrays (``np.memmap``, shared between processes
        through the page cache); the checksum is still verified, which reads each file once.

    Returns
    -------
    (arrays, meta) or None
        ``None`` when the entry is absent, or when it was broken: then a :class:`CacheWarning`
        says what was wrong and where, and the entry is deleted.
    """
    _check_name("key", key)
    path = cache_dir() / key
    if not path.exists():
        return None
    try:
        if not path.is_dir():
            raise _Broken("not a directory")
        manifest = _read_manifest(path)
        arrays = {
            name: _read_array(path, name, info, mmap) for name, info in manifest["files"].items()
        }
    except _Broken as exc:
        _discard(path, str(exc))
        return None
    return arrays, manifest["meta"]
