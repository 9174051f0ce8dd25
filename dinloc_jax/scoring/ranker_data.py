"""Training data of the ranker from results files: each `RESULTS.txt.jsonl` (the per-query records,
their candidates' cues) beside its `RESULTS.txt.config.json` (which dataset and split it localized),
the candidates' true errors from that split's ground truth.

- `ranker_examples(results, threshold)`: (x (Q, C, F), err (Q, C), valid (Q, C), sources).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from dinloc_jax.data.dataset import load
from dinloc_jax.evaluation.evaluate import pose_errors
from dinloc_jax.localization.records import read_records
from dinloc_jax.scoring.ranker import RANKER_FEATURES, RankerError, ranker_features, without_cues


def _split_of(jsonl: Path) -> tuple[Path, str]:
    """(dataset folder, split) from the settings file `localize` writes beside its records."""
    name = jsonl.name[:-len(".jsonl")] if jsonl.name.endswith(".jsonl") else jsonl.name
    cfg = jsonl.with_name(name + ".config.json")
    try:
        meta = json.loads(cfg.read_text(errors="replace"))
        return Path(meta["dataset"]), str(meta["split"])
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
        raise RankerError(f"{cfg}: cannot tell which dataset {jsonl} localized ({type(e).__name__}); "
                          f"give the records `dinloc localize` wrote, with their .config.json") from None


def ranker_examples(results: list[str | Path], threshold: tuple[float, float] = (0.25, 10.0),
                    drop: tuple[str, ...] = ()):
    """Every query with at least one candidate cue record: x (Q, C, F) raw features (zero-padded to
    the most candidates C; the cues `drop` unknown, `ranker.without_cues`), err (Q, C) true errors
    max(pos / threshold m, rot / threshold deg), valid (Q, C), and the source files. RankerError
    naming the file when a results file has no cues."""
    rows, sources = [], []
    for res in results:
        res = Path(res)
        jsonl = res if res.name.endswith(".jsonl") else res.with_name(res.name + ".jsonl")
        if not jsonl.is_file():
            raise RankerError(f"records file {jsonl} does not exist")
        data, split = _split_of(jsonl)
        sp = load(data, splits=(split,), check_files=False)[split]
        index = {n: i for i, n in enumerate(sp.names)}
        recs = read_records(jsonl, strict=True)
        before = len(rows)
        for name, r in recs.items():
            cands = [c for c in r.candidates if c.cues is not None]
            if name not in index or len(cands) < 2:
                continue
            i = index[name]
            pos, rot = pose_errors({k: (np.asarray(c.R), np.asarray(c.t)) for k, c in enumerate(cands)},
                                   list(range(len(cands))), np.repeat(sp.R[i:i + 1], len(cands), 0),
                                   np.repeat(sp.t[i:i + 1], len(cands), 0))
            x = ranker_features(without_cues([c.cues for c in cands], drop))
            rows.append((x, np.maximum(pos / threshold[0], rot / threshold[1])))
        if len(rows) == before:
            raise RankerError(f"{jsonl}: no query with two candidates carrying cues (records written before "
                              f"cues were recorded? localize again)")
        sources.append(str(jsonl.resolve()))
    C = max(len(e) for _, e in rows)
    x = np.zeros((len(rows), C, len(RANKER_FEATURES)), np.float32)
    err = np.zeros((len(rows), C), np.float32)
    valid = np.zeros((len(rows), C), bool)
    for q, (f, e) in enumerate(rows):
        x[q, :len(e)], err[q, :len(e)], valid[q, :len(e)] = f, np.minimum(e, 1e3), True
    return x, err, valid, sources
