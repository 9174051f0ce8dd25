"""The per-query record of a localization run (one JSON line of `RESULTS.txt.jsonl`).

A record holds the pose (or a failure code from `stages.FAILURE_CODES` and its message), what
each stage produced (retrieved images, match and inlier counts, every verified candidate) and
the stage timings. `localize` appends one a query and resumes from them; evaluation reads them
for the per-stage analysis.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path


@dataclass
class Candidate:
    """One verified candidate: the database image it came from, its PnP inliers, its error
    (None when nothing could be compared) and its world-to-camera pose R (3x3 list), t (3 list)."""
    db: str
    inliers: int
    error: float | None
    R: list
    t: list


@dataclass
class QueryRecord:
    name: str
    R: list | None = None                 # 3x3, world-to-camera; None when not localized
    t: list | None = None
    failure: str | None = None            # a code of stages.FAILURE_CODES
    reason: str | None = None             # human-readable message of the failure
    timings: dict[str, float] = field(default_factory=dict)
    retrieved: list[str] = field(default_factory=list)
    matches: list[int] = field(default_factory=list)
    inliers: list[int] = field(default_factory=list)
    candidates: list[Candidate] = field(default_factory=list)
    refinement: list[dict] = field(default_factory=list)   # per refined candidate: poses, costs, errors, accepted
    num_inliers: int | None = None
    selected: int | None = None           # index into candidates

    @property
    def localized(self) -> bool:
        return self.R is not None

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_dict(cls, d: dict) -> QueryRecord:
        d = dict(d)
        d["candidates"] = [Candidate(**c) for c in d.get("candidates", [])]
        known = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in d.items() if k in known})


def read_records(path: str | Path) -> dict[str, QueryRecord]:
    """{name: record} of a jsonl file; a line cut by an interruption is skipped (last one wins)."""
    out: dict[str, QueryRecord] = {}
    path = Path(path)
    if not path.exists():
        return out
    for line in path.read_text().splitlines():
        try:
            rec = QueryRecord.from_dict(json.loads(line))
        except (json.JSONDecodeError, TypeError, KeyError):
            continue
        out[rec.name] = rec
    return out
