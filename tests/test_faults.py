"""Bad input ends in a one-line error naming the file and what to do (exit status 2), never a
traceback: the corruption suite over every input file; run-level locks; and a dataset without
masks gets a map without masks by default."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from dinloc_jax.localization.mapping import MapError, load_map

sys.path.insert(0, str(Path(__file__).parent))
import fault_suite  # noqa: E402


def _dinloc(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dinloc_jax.cli", *args], capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def fault_fixture(tiny_dataset, tiny_map, tmp_path_factory):
    return fault_suite.make_fixture(tiny_dataset, tiny_map, tmp_path_factory.mktemp("faults"))


@pytest.mark.parametrize("label", [                 # the converter sources are frames of ../shared/data
    pytest.param(label, marks=pytest.mark.shared_data) if label.startswith(("TUM", "7-Scenes")) else label
    for label in fault_suite.TARGET_LABELS])
def test_every_fault_of_every_input_is_caught(fault_fixture, tmp_path, label):
    """The corruption suite (tests/fault_suite.py): this input x missing, empty, truncated, wrong
    type, wrong shape, NaN, wrong dtype, through the command that reads it: a one-line error naming
    the file and nothing of the output left, or a per-query failure naming it, or (caches) a
    rebuild; never a traceback or a silent answer."""
    target = next(t for t in fault_suite.targets(fault_fixture.dataset, fault_fixture.map) if t.label == label)
    outcomes = {}
    for i, fault in enumerate(fault_suite.FAULTS):
        outcome, detail = fault_suite.run_case(fault_fixture, target, fault, tmp_path / f"case{i}")
        outcomes[fault] = (outcome, detail)
        print(f"{label} / {fault}: {outcome} {detail}")
    defects = {f: d for f, (o, d) in outcomes.items() if o == "DEFECT"}
    assert not defects, defects
    assert any(o != "n/a" for o, _ in outcomes.values())


def test_the_command_line_prints_one_line_and_exits_2(tiny_map, tiny_dataset, tmp_path):
    """The suite runs the command line in-process; once as a user does, in a fresh process: a
    damaged map is one line on stderr, exit status 2, no results file."""
    broken = tmp_path / "map"
    shutil.copytree(tiny_map, broken, ignore=shutil.ignore_patterns("cache"))
    npz = broken / "map.npz"
    npz.write_bytes(npz.read_bytes()[:1000])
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


def test_every_writing_command_takes_its_outputs_lock(tiny_map, tiny_dataset, tmp_path):
    """convert, train-scorer and the ablation (like generate, build-map and localize) stop at once
    while another live run holds their output's lock, naming it."""
    from dinloc_jax.data.convert import convert_tum
    from dinloc_jax.evaluation.ablation import run_ablation
    from dinloc_jax.locks import LockError, run_lock
    from dinloc_jax.scoring.training import train_scorer

    calls = {
        "convert": (tmp_path / "conv", lambda out: convert_tum(fault_suite.SHARED_DATA / "tum_fr1_desk", out,
                                                               split_every=3, frames=6, progress=False)),
        "train-scorer": (tmp_path / "ckpt.npz", lambda out: train_scorer(
            [{"dataset": tiny_dataset, "map": tiny_map}], out.with_suffix(""), progress=False)),
        "ablation": (tmp_path / "abl", lambda out: run_ablation(tiny_map, tiny_dataset, "query_static", out,
                                                                progress=False, limit=1)),
    }
    for name, (out, call) in calls.items():
        if name == "convert" and not fault_suite.SHARED_DATA.is_dir():
            continue
        with run_lock(out, "test holder"):
            with pytest.raises(LockError, match=rf"{out.name}\.lock: another test holder \(process {os.getpid()}"):
                call(out)
        assert not out.with_name(out.name + ".lock").exists()


@pytest.mark.shared_data
@pytest.mark.parametrize("command", ["convert", "localize"])
def test_a_killed_run_resumes_to_the_uninterrupted_outputs(tiny_map, tiny_dataset, tmp_path, seed, command):
    """The crash suite's quick commands (tests/crash_suite.py runs all six): SIGKILL at a random
    point (seeded), a rerun, and the outputs equal an uninterrupted run's (also when what the killed
    run left already read as finished: then it must be complete)."""
    import random

    import crash_suite

    crash = crash_suite.crashes(tiny_dataset, tiny_map, tmp_path)[command]
    if command == "localize":                             # the first 6 queries: the kill lands mid-run
        crash.args = lambda o, args=crash.args: args(o) + ["--limit", "6"]
    ref = tmp_path / "reference" / "out"
    seconds = crash_suite.run(crash.args(ref))
    r = crash_suite.crash_once(crash, tmp_path / "killed", crash_suite.digest_tree(ref), seconds,
                               random.Random(seed))
    print(f"[crash] {command}: killed at {r['share']:.2f} of {seconds:.1f} s (killed: {r['killed']})")
    assert r["identical"], r
