"""What a miss looks like, beside where it was lost (`evaluate.miss_analysis`): for each query
missed at a threshold, one of

- `few matches`: no retrieved database image gave `FEW_MATCHES` raw matches or more (people in
  front of the camera, a bare wall, a view from far off: PnP had little to work on);
- `shifted`: the chosen pose's rotation is within the threshold's angle, its position outside the
  threshold's distance: the right heading at another position, which is what a repeated structure
  gives (the same view one texture repeat or one twin room along; on the synthetic scenes, whose
  floors, ceilings and walls repeat their textures exactly every 0.8-2 m, docs/results/candidates.md
  session 25); counted only where the threshold's angle is given;
- `elsewhere`: the chosen pose is more than 2 m or 45 deg from the truth (`evaluate.NEAR_M`,
  `NEAR_DEG`): another place was taken for this one;
- `near miss`: within 2 m and 45 deg of the truth, outside the threshold;
- `no pose`: the query failed with enough matches (no PnP consensus, no candidate scored).

`FEW_MATCHES` (50) is a round number that describes; the pipeline does not use it.
"""

from __future__ import annotations

import numpy as np

FEW_MATCHES = 50
MISS_KINDS = ("few matches", "shifted", "elsewhere", "near miss", "no pose")


def miss_kind(record, pos_m: float, rot_deg: float, near_m: float, near_deg: float,
              threshold_deg: float | None = None) -> str:
    """The kind (one of MISS_KINDS) of a missed query from its record (a `QueryRecord` or None) and
    its chosen pose's errors (inf when it has none); `threshold_deg`: the angle of the threshold it
    missed (None: no `shifted` kind)."""
    matches = list(record.matches) if record is not None else []
    if not matches or max(matches) < FEW_MATCHES:
        return "few matches"
    if not (np.isfinite(pos_m) and np.isfinite(rot_deg)):
        return "no pose"
    if threshold_deg is not None and rot_deg <= threshold_deg:
        return "shifted"
    return "elsewhere" if pos_m > near_m or rot_deg > near_deg else "near miss"


def kinds_by_cause(records: dict, names: list[str], pos: np.ndarray, rot: np.ndarray, causes: list[str | None],
                   near_m: float, near_deg: float, threshold_deg: float | None = None) -> dict[str, dict[str, int]]:
    """{cause: {kind: count}} over the missed queries (`causes` (Q,): each query's cause,
    `evaluate.MISS_CAUSES`, None for a hit); pos (Q,) m, rot (Q,) deg; `threshold_deg` the missed
    threshold's angle (`miss_kind`)."""
    table: dict[str, dict[str, int]] = {}
    for i, (n, cause) in enumerate(zip(names, causes)):
        if cause is not None:
            kind = miss_kind(records.get(n), float(pos[i]), float(rot[i]), near_m, near_deg, threshold_deg)
            table.setdefault(cause, dict.fromkeys(MISS_KINDS, 0))[kind] += 1
    return table


def format_kinds(kinds: dict[str, dict[str, dict[str, int]]], causes: tuple[str, ...], threshold: str) -> str:
    """Markdown table: per method (`kinds`: {method: kinds_by_cause}) and cause, the misses at
    `threshold` by kind."""
    lines = [f"| method | lost at {threshold} | " + " | ".join(MISS_KINDS) + " |",
             "|" + "---|" * (2 + len(MISS_KINDS))]
    for method, table in kinds.items():
        for cause in causes:
            if cause in table:
                lines.append(f"| {method} | {cause} | " + " | ".join(str(table[cause][k]) for k in MISS_KINDS) + " |")
    return "\n".join(lines)
