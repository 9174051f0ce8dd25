"""Bad input ends in a one-line error naming the file and what to do (exit status 2), never a
traceback: a damaged map; and a dataset without masks gets a map without masks by default."""

from __future__ import annotations

import shutil
import subprocess
import sys

import pytest

from dinloc_jax.localization.mapping import MapError, load_map


def _dinloc(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dinloc_jax.cli", *args], capture_output=True, text=True, timeout=600)


@pytest.mark.parametrize("damage", ["truncated", "empty", "not_a_zip", "missing"])
def test_a_damaged_map_is_a_clear_error(tiny_map, tiny_dataset, tmp_path, damage):
    broken = tmp_path / "map"
    shutil.copytree(tiny_map, broken, ignore=shutil.ignore_patterns("cache"))
    npz = broken / "map.npz"
    data = npz.read_bytes()
    if damage == "truncated":
        npz.write_bytes(data[: len(data) // 2])
    elif damage == "empty":
        npz.write_bytes(b"")
    elif damage == "not_a_zip":
        npz.write_text("this is not an npz file\n")
    else:
        npz.unlink()
    with pytest.raises(MapError, match="map.npz: cannot be read.*rebuild it with `dinloc build-map"):
        load_map(broken)
    r = _dinloc("localize", str(broken), str(tiny_dataset), "--split", "query_static", "--out",
                str(tmp_path / "r.txt"), "--limit", "1")
    assert r.returncode == 2, r.stderr[-2000:]
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert str(npz) in r.stderr and "--force" in r.stderr
    assert not (tmp_path / "r.txt").exists()


def test_a_dataset_without_masks_defaults_to_segmenter_none(tmp_path):
    """`dinloc build-map` without --segmenter: oracle where the db split has instance masks, else
    none; `dinloc localize` without --segmenter follows the map's (map.json)."""
    import json

    from dinloc_jax.cli import _map_segmenter
    from dinloc_jax.localization.mapping import FORMAT_VERSION, default_segmenter

    (tmp_path / "real" / "db" / "rgb").mkdir(parents=True)
    assert default_segmenter(tmp_path / "real") == "none"
    (tmp_path / "synthetic" / "db" / "instances").mkdir(parents=True)
    assert default_segmenter(tmp_path / "synthetic") == "oracle"
    (tmp_path / "map").mkdir()
    (tmp_path / "map" / "map.json").write_text(json.dumps({"format": FORMAT_VERSION, "config": {"segmenter": "none"}}))
    assert _map_segmenter(str(tmp_path / "map")) == "none"
    assert _map_segmenter(str(tmp_path / "no_map")) == "oracle"      # localize then reports the missing map


def test_a_second_run_on_the_same_output_stops_at_once(tmp_path):
    """A live holder: the second run fails naming the lock and the holder's pid; a dead holder's
    lock (stale) is taken over; the lock is gone after the run."""
    import json
    import os

    from dinloc_jax.locks import LockError, lock_path, run_lock

    target = tmp_path / "results.txt"
    with run_lock(target, "dinloc localize") as lock:
        assert json.loads(lock.read_text())["pid"] == os.getpid()
        child = subprocess.run([sys.executable, "-c", f"from dinloc_jax.locks import run_lock\n"
                                f"with run_lock({str(target)!r}, 'dinloc localize'): pass"],
                               capture_output=True, text=True, timeout=120)
        assert child.returncode != 0 and "LockError" in child.stderr
        assert str(lock) in child.stderr and f"process {os.getpid()}" in child.stderr
    assert not lock_path(target).exists()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    lock_path(target).write_text(json.dumps({"pid": int(dead.stdout), "host": __import__("socket").gethostname()}))
    with run_lock(target) as lock:                      # stale: its process has exited
        assert json.loads(lock.read_text())["pid"] == os.getpid()
    with pytest.raises(LockError, match="another run"):
        with run_lock(target):
            with run_lock(target):
                pass


def test_localize_refuses_a_second_run_on_the_same_results(tiny_map, tiny_dataset, tmp_path):
    from dinloc_jax.locks import run_lock

    out = tmp_path / "r.txt"
    with run_lock(out, "dinloc localize"):
        r = _dinloc("localize", str(tiny_map), str(tiny_dataset), "--split", "query_static", "--out", str(out),
                    "--limit", "1")
    assert r.returncode == 2 and "r.txt.lock" in r.stderr and "another dinloc localize" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not out.exists()
