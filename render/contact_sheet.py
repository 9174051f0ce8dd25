"""Contact sheet of a generated dataset: database cutouts, then static / dynamic query pairs with
the instance-mask overlay (red: dynamic class, yellow: unknown class, blue: static instances;
objects added or moved for query_dynamic are outlined in white).

    python -m render.contact_sheet DATASET OUT.png
"""

from __future__ import annotations

import sys

import cv2
import numpy as np

from dinloc_jax.data.dataset import load

COLORS = {"dynamic": (230, 40, 40), "unknown": (240, 200, 30), "static": (40, 90, 230)}


def overlay(rgb: np.ndarray, ids: np.ndarray, table: dict, classes: dict, alpha: float = 0.5) -> np.ndarray:
    out = rgb.astype(np.float32).copy()
    for i, name in table.items():
        m = ids == i
        out[m] = (1 - alpha) * out[m] + alpha * np.asarray(COLORS[classes.get(name, "unknown")], np.float32)
    return out.astype(np.uint8)


def contact_sheet(root: str, n_db: int = 6, n_query: int = 3, width: int = 336) -> np.ndarray:
    ds = load(root)
    db, qd = ds["db"], ds["query_dynamic"]
    tiles = []
    step = max(1, len(db) // n_db)
    db_names = [db.names[(k * step + k * 7) % len(db)] for k in range(n_db)]
    tiles += [ds.read_rgb("db", n) for n in db_names]
    occ = sorted(qd.names, key=lambda n: -qd.occupancy.get(n, 0))
    for n in occ[:n_query]:
        tiles.append(ds.read_rgb("query_static", n))
        tiles.append(ds.read_rgb("query_dynamic", n))
        ids, table = ds.read_instances("query_dynamic", n)
        tiles.append(overlay(ds.read_rgb("query_dynamic", n), ids, table, ds.classes))
    h = round(width * ds.intrinsics.height / ds.intrinsics.width)
    tiles = [cv2.resize(t, (width, h), interpolation=cv2.INTER_AREA) for t in tiles]
    rows = [np.hstack(tiles[i:i + 3]) for i in range(0, len(tiles), 3)]
    return np.vstack(rows)


if __name__ == "__main__":
    sheet = contact_sheet(sys.argv[1])
    cv2.imwrite(sys.argv[2], sheet[..., ::-1])
    print(f"wrote {sys.argv[2]} ({sheet.shape[1]}x{sheet.shape[0]})")
