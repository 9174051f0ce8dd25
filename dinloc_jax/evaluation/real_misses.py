"""Where precision goes on real data: every miss at a precise threshold (default (5 cm, 2 deg)) with
its cause and what was measured about it.

- `classify_misses(records, names, R_gt, t_gt, ...)`: one row per miss: its errors, which part misses
  (rotation, translation or both), the best candidate's errors, the cause, the camera's angular speed.
- `cause_counts(rows)`, `format_misses(rows)`: the (cause, count) table and the per-miss table.

Causes: `failed` (no pose), `refinement` (the run without refinement, when given, was within the
threshold and this one is not), `selection` (a verified candidate was within it, another was
chosen), `pose` (no candidate within it: PnP on the retrieved images never came close enough).
"""

from __future__ import annotations

import numpy as np

from dinloc_jax.evaluation.evaluate import hits_at, pose_errors

REAL_MISS_CAUSES = ("failed", "refinement", "selection", "pose")


def classify_misses(records: dict, names: list[str], R_gt: np.ndarray, t_gt: np.ndarray, *,
                    threshold: tuple[float, float] = (0.05, 2.0), angular_speed: np.ndarray | None = None,
                    unrefined: dict | None = None) -> list[dict]:
    """Rows for the queries of `names` (ground truth R_gt (Q, 3, 3), t_gt (Q, 3), world-to-camera)
    whose record {name: QueryRecord} is outside `threshold` (metres, degrees). `angular_speed` (Q,)
    deg/s; `unrefined`: {name: (R, t)} of the same run without refinement (for the `refinement`
    cause). Errors in cm and degrees."""
    d, a = threshold
    speed = np.full(len(names), np.nan) if angular_speed is None else np.asarray(angular_speed, float)
    rows = []
    for i, n in enumerate(names):
        r = records.get(n)
        one = (R_gt[i:i + 1], t_gt[i:i + 1])
        if r is None or not r.localized:
            rows.append({"query": n, "cause": "failed", "position_cm": None, "rotation_deg": None, "misses": "-",
                         "best_position_cm": None, "best_rotation_deg": None, "inliers": None,
                         "angular_speed_deg_s": _num(speed[i])})
            continue
        pos, rot = (float(x[0]) for x in pose_errors({n: (np.asarray(r.R), np.asarray(r.t))}, [n], *one))
        if hits_at(np.array([pos]), np.array([rot]), d, a)[0]:
            continue
        cp, cr = pose_errors({k: (np.asarray(c.R), np.asarray(c.t)) for k, c in enumerate(r.candidates)},
                             list(range(len(r.candidates))), np.repeat(one[0], len(r.candidates), 0),
                             np.repeat(one[1], len(r.candidates), 0))
        b = int(np.argmin(np.maximum(cp / d, cr / a))) if len(cp) else None
        cause = "pose"
        if b is not None and cp[b] <= d and cr[b] <= a:
            cause = "selection"
        if unrefined is not None and n in unrefined:
            up, ur = pose_errors({n: unrefined[n]}, [n], *one)
            if hits_at(up, ur, d, a)[0]:
                cause = "refinement"
        part = "both" if pos > d and rot > a else ("rotation" if rot > a else "translation")
        rows.append({"query": n, "cause": cause, "position_cm": 100 * pos, "rotation_deg": rot, "misses": part,
                     "best_position_cm": None if b is None else float(100 * cp[b]),
                     "best_rotation_deg": None if b is None else float(cr[b]),
                     "inliers": r.num_inliers, "angular_speed_deg_s": _num(speed[i])})
    return rows


def cause_counts(rows: list[dict]) -> dict[str, int]:
    """{cause: misses} over REAL_MISS_CAUSES, and by the part that misses."""
    out = {c: sum(r["cause"] == c for r in rows) for c in REAL_MISS_CAUSES}
    for part in ("rotation", "translation", "both"):
        out[f"misses {part}"] = sum(r["misses"] == part for r in rows)
    return out


def format_misses(rows: list[dict]) -> str:
    """Markdown table, one line a miss."""
    lines = ["| query | cause | error (cm, deg) | misses | best candidate (cm, deg) | inliers | turning (deg/s) |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        err = "-" if r["position_cm"] is None else f"{r['position_cm']:.1f}, {r['rotation_deg']:.2f}"
        best = "-" if r["best_position_cm"] is None else f"{r['best_position_cm']:.1f}, {r['best_rotation_deg']:.2f}"
        speed = "-" if r["angular_speed_deg_s"] is None else f"{r['angular_speed_deg_s']:.0f}"
        lines.append(f"| {r['query']} | {r['cause']} | {err} | {r['misses']} | {best} | {r['inliers']} | {speed} |")
    return "\n".join(lines)


def _num(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None
