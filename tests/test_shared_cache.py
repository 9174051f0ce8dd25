"""Caches that several processes use at once (two localize runs on one map, Ray workers beside
their driver): `locks.shared_file` makes them wait on each other instead of failing on HDF5's own
lock, and a file held open outside the library is reported by name, never taken for a damaged one."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import h5py
import numpy as np
import pytest

from dinloc_jax.locks import FileBusyError, shared_file

WRITER = textwrap.dedent("""
    import sys
    import numpy as np
    from dinloc_jax.features.local import FeatureCache, Features
    directory, tag, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
    rng = np.random.default_rng(int(sys.argv[4]))
    for i in range(n):
        cache = FeatureCache(directory, "xfeat+mnn")                 # opens the file for writing
        k = rng.random((50, 2), np.float32)
        cache.put_many({f"db/{tag}{i}": Features(k, rng.random((50, 64), np.float32), k[:, 0])})
        got = cache.get(f"db/{tag}{i}")
        assert got is not None and np.array_equal(got.keypoints, k), (tag, i)
        cache.get(f"db/{'b' if tag == 'a' else 'a'}{i // 2}")    # the other's, written or not yet
    print("ok")
""")


def test_two_processes_write_one_feature_cache_at_once(tmp_path, seed):
    """Before the lock: the second process's open failed with errno 11, and FeatureCache moved the
    other's file aside as 'corrupt'."""
    procs = [subprocess.Popen([sys.executable, "-c", WRITER, str(tmp_path), tag, "60", str(seed + i)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i, tag in enumerate("ab")]
    outs = [p.communicate(timeout=300) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0 and out.strip() == "ok", err[-2000:]
    assert not list(tmp_path.glob("*.corrupt"))
    with h5py.File(tmp_path / "features-xfeat_mnn.h5", "r") as f:
        assert sorted(f["db"]) == sorted(f"{t}{i}" for t in "ab" for i in range(60))


def test_a_file_held_outside_the_lock_is_named_not_moved(tmp_path):
    path = tmp_path / "features-xfeat_mnn.h5"
    with h5py.File(path, "w") as f:
        f["x"] = np.arange(3)
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import sys, h5py
        f = h5py.File({str(path)!r}, "a")
        print("open", flush=True)
        sys.stdin.read()
    """)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "open"
        with pytest.raises(FileBusyError, match=str(path)), shared_file(path, "r", wait_s=0.5):
            pass
    finally:
        holder.communicate("", timeout=30)
    assert path.exists() and not list(tmp_path.glob("*.corrupt"))
    with shared_file(path, "r") as f:                            # free again
        assert f["x"][()].tolist() == [0, 1, 2]


def test_a_damaged_file_still_reads_as_damaged(tmp_path):
    path = tmp_path / "x.h5"
    path.write_bytes(b"not hdf5" * 64)
    with pytest.raises(OSError) as info, shared_file(path, "a", wait_s=0.5):
        pass
    assert not isinstance(info.value, FileBusyError)
