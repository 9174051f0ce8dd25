"""The crash suite: a command killed (SIGKILL, its whole process group) at a random point and run
again must end with the outputs of an uninterrupted run, and a killed run must never leave an
output that reads as finished.

Each `Crash` runs its command once uninterrupted (the reference, timed), then, for each kill, in a
fresh folder: starts it, kills it after a random share (seeded, printed) of the reference's time,
runs it again to the end (unless the kill came after its output was complete) and compares the
outputs' digests with the reference's (so nothing that reads as finished can be partial): files
byte for byte, npz array by array, JSON and JSONL with their timing fields left out (timings are
the one thing a rerun changes).

`python tests/crash_suite.py WORK [--kills N] [--seed S] [--only NAME ...]` prints the table
(docs/results/robustness.md) on `tiny`; tests/test_faults.py runs the quick commands in CI.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from fault_suite import link_tum_source  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
VOLATILE = {"timings", "seconds", "stage_seconds"}          # JSON keys a rerun may change


def _sha(data: bytes) -> str:
    return hashlib.sha1(data).hexdigest()[:16]


def _json_digest(obj):
    if isinstance(obj, dict):
        return {k: _json_digest(v) for k, v in sorted(obj.items()) if k not in VOLATILE}
    if isinstance(obj, list):
        return [_json_digest(v) for v in obj]
    return obj


def digest_tree(root: Path) -> dict[str, str]:
    """{relative path: digest} of every file under `root` (or of `root` and its siblings with the
    same stem when it is a file), locks, temp files, caches and timings.json (timings only) left out."""
    if root.is_file() or not root.exists():
        files = sorted(p for p in root.parent.glob(root.name + "*") if p.is_file())
        base = root.parent
    else:
        files = sorted(p for p in root.rglob("*") if p.is_file())
        base = root
    out = {}
    for p in files:
        rel = str(p.relative_to(base))
        if (p.name.endswith((".lock", ".tmp")) or p.name == "timings.json" or "/cache/" in f"/{rel}"
                or "scorer_pairs" in rel):
            continue
        if p.suffix == ".npz":
            with np.load(p) as z:
                out[rel] = _sha(b"".join(k.encode() + z[k].tobytes() for k in sorted(z.files)))
        elif p.suffix == ".json":
            out[rel] = _sha(json.dumps(_json_digest(json.loads(p.read_text())), sort_keys=True).encode())
        elif p.suffix == ".jsonl":
            recs = sorted((json.dumps(_json_digest(json.loads(ln)), sort_keys=True)
                           for ln in p.read_text().splitlines()), key=lambda r: json.loads(r)["name"])
            out[rel] = _sha("\n".join(recs).encode())
        else:
            out[rel] = _sha(p.read_bytes())
    return out


@dataclass
class Crash:
    """`args(out)` is the command line writing into `out`; `finished(out)` says whether an output
    reads as finished (then it must equal the uninterrupted run's)."""
    name: str
    args: Callable[[Path], list[str]]
    finished: Callable[[Path], bool]
    compare: str = "bytes, arrays, JSON without timings"


def run(args: list[str], timeout: float = 1800) -> float:
    t0 = time.perf_counter()
    r = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} failed ({r.returncode}): {r.stderr[-1500:]}")
    return time.perf_counter() - t0


def kill_after(args: list[str], seconds: float) -> bool:
    """Starts `args` in a process group of its own and SIGKILLs the group after `seconds`;
    True when it was killed (False: it had already exited)."""
    p = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        p.wait(timeout=seconds)
        return False
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        p.wait()
        return True


def crash_once(crash: Crash, work: Path, reference: dict[str, str], ref_seconds: float, rng: random.Random
               ) -> dict:
    """One kill at a random point and a rerun; {share, killed, finished_before_kill, identical,
    differ}. A kill that lands after the output was complete (the command was exiting) leaves an
    output that reads as finished: it must then equal the reference as it is (no rerun: a finished
    map or dataset is not rebuilt without --force)."""
    out = work / "out"
    share = rng.uniform(0.1, 0.9)
    killed = kill_after(crash.args(out), share * ref_seconds)
    finished = crash.finished(out)
    if not finished:
        run(crash.args(out))
    got = digest_tree(out)
    differ = sorted(k for k in set(got) | set(reference) if got.get(k) != reference.get(k))
    return {"share": share, "killed": killed, "finished_before_kill": killed and finished, "identical": not differ,
            "differ": differ[:5]}


def dinloc(*args: str) -> list[str]:
    return [sys.executable, "-m", "dinloc_jax.cli", *args]


def crashes(dataset: Path, map_dir: Path, work: Path) -> dict[str, Crash]:
    """The commands on `tiny` (and on frames of ../shared/data for the converter)."""
    tum = link_tum_source(work / "tum_src", 24)
    hard = work / "hard.txt"
    return {
        "generate": Crash("generate", lambda o: dinloc("generate", "--preset", "tiny", "--seed", "3", "--out", str(o)),
                          lambda o: (o / "summary.json").exists()),
        "build-map": Crash("build-map", lambda o: dinloc("build-map", str(dataset), "--out", str(o), "--virtual-views",
                                                         "off"),
                           lambda o: (o / "map.json").exists()),
        "localize": Crash("localize", lambda o: dinloc("localize", str(map_dir), str(dataset), "--split",
                                                       "query_dynamic", "--variant", "d-inloc", "--out", str(o)),
                          lambda o: o.exists()),
        "train-scorer": Crash("train-scorer", lambda o: dinloc(
            "train-scorer", str(dataset), "--map", str(map_dir), "--out", str(o / "scorer"), "--width", "96",
            "--height", "64", "--epochs", "1", "--limit", "40", "--hard-negatives", str(hard)),
            lambda o: (o / "scorer.json").exists()),
        "convert": Crash("convert", lambda o: dinloc("convert", "tum", str(tum), "--out", str(o), "--split-every",
                                                     "3"), lambda o: (o / "summary.json").exists()),
        "ablation": Crash("ablation", lambda o: [sys.executable, "experiments/ablation.py", str(map_dir), str(dataset),
                                                 "--split", "query_dynamic", "--out", str(o), "--limit", "4"],
                          lambda o: (o / "ablation.md").exists()),
    }


def prepare_hard_negatives(map_dir: Path, dataset: Path, work: Path) -> None:
    """train-scorer's hard negatives: a results file of 3 queries."""
    if not (work / "hard.txt").exists():
        run(dinloc("localize", str(map_dir), str(dataset), "--split", "query_dynamic", "--variant", "inloc",
                   "--out", str(work / "hard.txt"), "--limit", "3"))


def suite(dataset: Path, map_dir: Path, work: Path, names: list[str], kills: int, seed: int) -> list[dict]:
    from tqdm import tqdm

    work.mkdir(parents=True, exist_ok=True)
    prepare_hard_negatives(map_dir, dataset, work)
    table = crashes(dataset, map_dir, work)
    rows = []
    rng = random.Random(seed)
    for name in tqdm(names, desc="crash suite"):
        crash = table[name]
        ref_dir = work / f"{name}-reference" / "out"
        ref_seconds = run(crash.args(ref_dir))
        reference = digest_tree(ref_dir)
        for k in range(kills):
            case = work / f"{name}-kill{k}"
            r = crash_once(crash, case, reference, ref_seconds, rng)
            rows.append({"command": name, "seconds": ref_seconds, **r})
            print(f"[crash] {name} kill {k}: at {r['share']:.2f} of {ref_seconds:.0f} s, killed {r['killed']}, "
                  f"identical {r['identical']} {r['differ'] or ''}", flush=True)
    return rows


if __name__ == "__main__":
    import argparse

    p = argparse.ArgumentParser()
    p.add_argument("work", type=Path)
    p.add_argument("--kills", type=int, default=3)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--only", nargs="*", default=None)
    a = p.parse_args()
    seed = a.seed if a.seed is not None else random.SystemRandom().randrange(2**31)
    print(f"[seed] crash suite: --seed {seed}")
    data, map_dir = a.work / "tiny", a.work / "tiny_map"
    if not (data / "summary.json").exists():
        run(dinloc("generate", "--preset", "tiny", "--seed", "0", "--out", str(data)))
    if not (map_dir / "map.json").exists():
        run(dinloc("build-map", str(data), "--out", str(map_dir), "--virtual-views", "off"))
    names = a.only or ["convert", "localize", "generate", "build-map", "train-scorer", "ablation"]
    rows = suite(data, map_dir, a.work / "crash", names, a.kills, seed)
    print("| command | uninterrupted (s) | kills | killed before it exited | of those, output already complete | "
          "outputs identical to the uninterrupted run |\n|---|---|---|---|---|---|")
    for name in names:
        rs = [r for r in rows if r["command"] == name]
        print(f"| {name} | {rs[0]['seconds']:.0f} | {len(rs)} | {sum(r['killed'] for r in rs)} | "
              f"{sum(r['finished_before_kill'] for r in rs)} | {sum(r['identical'] for r in rs)} of {len(rs)} |")
