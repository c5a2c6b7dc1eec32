"""The operator cache: atomic writes, verified reads, corrupt entries reported and discarded."""

import json
import os
import pathlib
import re

import numpy as np
import pytest

from mjbem.bem import cache
from mjbem.bem.cache import CacheWarning


@pytest.fixture
def cdir(tmp_path, monkeypatch):
    d = tmp_path / "cache"
    monkeypatch.setenv("MJBEM_CACHE_DIR", str(d))
    return d


@pytest.fixture
def entry(cdir):
    rng = np.random.default_rng(1)
    arrays = {"xi": rng.normal(size=(30, 30)).astype(np.float32), "index": np.arange(7)}
    key = cache.cache_key(arrays["xi"], 0.45, "bem-v1")
    path = cache.store(key, arrays, {"nu": 0.45, "method": "bem-v1", "n": 10})
    return key, arrays, path


def test_cache_dir_resolution(tmp_path, monkeypatch):
    monkeypatch.setenv("MJBEM_CACHE_DIR", str(tmp_path / "a"))
    assert cache.cache_dir() == tmp_path / "a"
    monkeypatch.delenv("MJBEM_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache.cache_dir() == tmp_path / "xdg" / "mjbem"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache.cache_dir() == tmp_path / "home" / ".cache" / "mjbem"


def test_roundtrip(entry):
    key, arrays, path = entry
    assert path.is_dir() and (path / "manifest.json").is_file() and (path / "xi.npy").is_file()
    got, meta = cache.load(key)
    assert meta == {"nu": 0.45, "method": "bem-v1", "n": 10}
    assert set(got) == set(arrays)
    for name in arrays:
        assert got[name].dtype == arrays[name].dtype
        np.testing.assert_array_equal(got[name], arrays[name])


def test_absent_is_none(cdir):
    assert cache.load(cache.cache_key("nothing")) is None


def test_key_sensitivity():
    a = np.linspace(0.0, 1.0, 12).reshape(4, 3)
    base = cache.cache_key(a, 0.3, 5, "v1")
    assert base == cache.cache_key(a.copy(), 0.3, 5, "v1")
    assert re.fullmatch(r"[0-9a-f]{64}", base), base  # a SHA-256 hex digest
    b = a.copy()
    b.reshape(-1).view(np.uint8)[17] ^= 1  # one bit of one byte
    assert cache.cache_key(b, 0.3, 5, "v1") != base
    assert cache.cache_key(a, 0.30000000000000004, 5, "v1") != base
    assert cache.cache_key(a, 0.3, 6, "v1") != base
    assert cache.cache_key(a, 0.3, 5, "v2") != base
    assert cache.cache_key(0.3, a, 5, "v1") != base  # order matters
    assert cache.cache_key(a.reshape(3, 4), 0.3, 5, "v1") != base  # shape
    assert cache.cache_key(a.astype(np.float32), 0.3, 5, "v1") != base  # dtype
    assert cache.cache_key("ab", "c") != cache.cache_key("a", "bc")
    assert cache.cache_key(1) != cache.cache_key(1.0) != cache.cache_key(True)
    assert cache.cache_key(np.float64(0.3)) == cache.cache_key(0.3)
    with pytest.raises(TypeError):
        cache.cache_key(object())


def _assert_discarded(key, path, match):
    with pytest.warns(CacheWarning, match=match):
        assert cache.load(key) is None
    assert not path.exists()
    assert cache.load(key) is None  # second time: simply absent, no warning


def test_truncated_file_detected_and_recomputed(entry):
    key, arrays, path = entry
    npy = path / "xi.npy"
    data = npy.read_bytes()
    npy.write_bytes(data[: len(data) // 2])
    _assert_discarded(key, path, r"xi\.npy has \d+ bytes, manifest says \d+ \(truncated\?\)")
    # The caller recomputes and stores again.
    cache.store(key, arrays, {"again": True})
    assert cache.load(key)[1] == {"again": True}


def test_flipped_byte_detected(entry):
    key, _, path = entry
    npy = path / "xi.npy"
    data = bytearray(npy.read_bytes())
    data[-5] ^= 0x40
    npy.write_bytes(bytes(data))
    _assert_discarded(key, path, r"checksum mismatch in .*xi\.npy")


def test_missing_file_detected(entry):
    key, _, path = entry
    (path / "index.npy").unlink()
    _assert_discarded(key, path, r"missing file .*index\.npy")


def test_garbage_manifest_detected(entry):
    key, _, path = entry
    (path / "manifest.json").write_text("{not json")
    _assert_discarded(key, path, r"unreadable manifest .*manifest\.json")


def test_wrong_structure_manifest_detected(entry):
    key, _, path = entry
    (path / "manifest.json").write_text(json.dumps([1, 2, 3]))
    _assert_discarded(key, path, r"unexpected structure")


def test_corrupt_header_with_consistent_manifest(entry):
    """A file whose bytes match a (rewritten) manifest but is not an .npy still fails to load."""
    key, _, path = entry
    npy = path / "index.npy"
    npy.write_bytes(b"garbage" * 10)
    manifest = json.loads((path / "manifest.json").read_text())
    import hashlib

    manifest["files"]["index"]["bytes"] = 70
    manifest["files"]["index"]["sha256"] = hashlib.sha256(b"garbage" * 10).hexdigest()
    (path / "manifest.json").write_text(json.dumps(manifest))
    _assert_discarded(key, path, r"cannot read .*index\.npy")


def test_crash_during_store_leaves_nothing_valid(cdir, monkeypatch):
    key = cache.cache_key("crash")

    def crash(src, dst):
        raise OSError("simulated crash before the rename")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError, match="simulated crash"):
        cache.store(key, {"a": np.ones(5)}, {})
    monkeypatch.undo()
    assert not (cdir / key).exists()
    assert cache.load(key) is None
    # Nothing visible besides hidden temporaries (none here: the failed store cleaned up).
    assert [p.name for p in cdir.iterdir() if not p.name.startswith(".")] == []


def test_leftover_temp_dir_is_never_read(cdir, entry):
    """A temporary directory left by a killed process (complete or not) is not an entry."""
    key, _, path = entry
    tmp = cdir / f".tmp-{key[:16]}-killed"
    path.rename(tmp)
    assert cache.load(key) is None
    # And stale temporaries are swept by a later store.
    old = 1e9
    os.utime(tmp, (old, old))
    cache.store(cache.cache_key("other"), {"a": np.zeros(2)}, {})
    assert not tmp.exists()


def test_concurrent_writer_loses_quietly(entry):
    key, arrays, path = entry
    before = (path / "manifest.json").read_text()
    again = cache.store(key, arrays, {"late": True})  # same key: the existing entry wins
    assert again == path
    assert (path / "manifest.json").read_text() == before
    assert [p.name for p in path.parent.iterdir() if p.name.startswith(".tmp-")] == []


def test_mmap_load_read_only(entry):
    key, arrays, _ = entry
    got, _ = cache.load(key, mmap=True)
    xi = got["xi"]
    assert isinstance(xi, np.memmap)
    assert not xi.flags.writeable
    np.testing.assert_array_equal(xi, arrays["xi"])
    with pytest.raises(ValueError):
        xi[0, 0] = 1.0


def test_mmap_load_still_verifies(entry):
    key, _, path = entry
    npy = path / "xi.npy"
    data = bytearray(npy.read_bytes())
    data[200] ^= 1
    npy.write_bytes(bytes(data))
    with pytest.warns(CacheWarning, match="checksum mismatch"):
        assert cache.load(key, mmap=True) is None


def test_bad_names_and_meta(cdir):
    with pytest.raises(ValueError, match="cache key"):
        cache.store("../escape", {}, {})
    with pytest.raises(ValueError, match="array name"):
        cache.store("k", {"a/b": np.zeros(1)}, {})
    with pytest.raises(TypeError):
        cache.store("k", {"a": np.zeros(1)}, {"bad": object()})
    assert not (cdir / "k").exists()


def test_stored_files_are_plain_npy(entry):
    _, arrays, path = entry
    xi = np.load(pathlib.Path(path) / "xi.npy", mmap_mode="r")
    np.testing.assert_array_equal(xi, arrays["xi"])
