"""The per-query record of a localization run (one JSON line of `RESULTS.txt.jsonl`).

A record holds the pose (or a failure code from `stages.FAILURE_CODES` and its message), what
each stage produced (retrieved images, match and inlier counts, every verified candidate) and
the stage timings. `localize` appends one a query and resumes from them; evaluation reads them
for the per-stage analysis.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path


@dataclass
class Candidate:
    """One verified candidate: the database image it came from, its PnP inliers, its error
    (None when nothing could be compared), its world-to-camera pose R (3x3 list), t (3 list) and
    its verification cues ({name: number or None}, `verification_cues.CUE_NAMES`; None in records
    written before they were recorded)."""
    db: str
    inliers: int
    error: float | None
    R: list
    t: list
    cues: dict | None = None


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
        """The record of a decoded JSON line; `RecordError` when a field has the wrong type,
        shape or a non-finite value."""
        if not isinstance(d, dict) or not isinstance(d.get("name"), str):
            raise RecordError("not a query record (needs an object with a string `name`)")
        d = dict(d)
        _check_pose(d.get("R"), d.get("t"), "pose", optional=True)
        cands = d.get("candidates", [])
        if not isinstance(cands, list):
            raise RecordError("`candidates` is not a list")
        for i, c in enumerate(cands):
            if not isinstance(c, dict) or not isinstance(c.get("db"), str) or not _is_int(c.get("inliers")):
                raise RecordError(f"candidate {i}: needs a string `db` and an integer `inliers`")
            if c.get("error") is not None and not _is_number(c["error"]):
                raise RecordError(f"candidate {i}: `error` is not a number")
            _check_pose(c.get("R"), c.get("t"), f"candidate {i}")
            cues = c.get("cues")
            if cues is not None and not (isinstance(cues, dict) and all(
                    isinstance(k, str) and (v is None or _is_number(v)) for k, v in cues.items())):
                raise RecordError(f"candidate {i}: `cues` is not an object of finite numbers (or nulls)")
        for key in ("matches", "inliers"):
            if not isinstance(d.get(key, []), list) or not all(_is_int(v) for v in d.get(key, [])):
                raise RecordError(f"`{key}` is not a list of integers")
        if d.get("selected") is not None and not (_is_int(d["selected"]) and 0 <= d["selected"] < len(cands)):
            raise RecordError(f"`selected` {d['selected']!r} is not the index of a candidate")
        known = set(cls.__dataclass_fields__)
        try:
            d["candidates"] = [Candidate(**{k: c[k] for k in Candidate.__dataclass_fields__ if k in c}) for c in cands]
            return cls(**{k: v for k, v in d.items() if k in known})
        except TypeError as e:
            raise RecordError(str(e)) from None


class RecordError(ValueError):
    """A jsonl line that is not a valid query record."""


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _check_pose(R, t, what: str, optional: bool = False) -> None:
    if optional and R is None and t is None:
        return
    ok_R = isinstance(R, list) and len(R) == 3 and all(isinstance(r, list) and len(r) == 3 and
                                                       all(_is_number(v) for v in r) for r in R)
    ok_t = isinstance(t, list) and len(t) == 3 and all(_is_number(v) for v in t)
    if not (ok_R and ok_t):
        raise RecordError(f"{what}: R must be 3 x 3 and t 3 finite numbers")


def read_records(path: str | Path, *, strict: bool = False) -> dict[str, QueryRecord]:
    """{name: record} of a jsonl file (last one wins); {} when it does not exist. A last line
    without its newline (cut by a kill) is skipped. Any other line that is not a valid record is
    skipped too (a resume runs its query again), or with `strict` raises `RecordError` naming the
    file and line."""
    records, bad = scan_records(path)
    if strict and bad:
        k, why = bad[0]
        raise RecordError(f"{path}:{k}: not a query record ({why}); run `dinloc localize` again with the same "
                          f"settings to redo that query")
    return records


def scan_records(path: str | Path) -> tuple[dict[str, QueryRecord], list[tuple[int, str]]]:
    """(records, [(line number, why)] of the lines that are not valid records), a last line cut
    by a kill (no newline) left out of both."""
    out: dict[str, QueryRecord] = {}
    bad: list[tuple[int, str]] = []
    path = Path(path)
    if not path.exists():
        return out, bad
    text = path.read_text(errors="replace")
    lines = text.splitlines()
    for k, line in enumerate(lines, 1):
        try:
            rec = QueryRecord.from_dict(json.loads(line))
        except (ValueError, TypeError, KeyError) as e:      # JSONDecodeError and RecordError are ValueErrors
            if not (k == len(lines) and not text.endswith("\n")):
                bad.append((k, str(e)))
            continue
        out[rec.name] = rec
    return out, bad
