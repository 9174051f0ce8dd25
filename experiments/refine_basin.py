"""Convergence basin of the featuremetric refinement: from query poses perturbed from the truth by
fixed magnitudes (random directions and axes, uniform on the sphere), the fraction that ends
within (5 cm, 1 deg) and the median final error, per (translation, rotation) bin. All the bins
of one query are refined in one vmap'ed call against renders of the map mesh.

    python experiments/refine_basin.py --data out/small --map out/small_map [--split query_static]
        [--queries 24] [--meters 0.05 0.1 0.2 0.3 0.5] [--degrees 2 5 10 15] [--texture 0] [--out out/refine_basin]

Writes --out/basin.json, basin.md and basin.png (two heatmaps).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from dinloc_jax.data.dataset import load
from dinloc_jax.jax_setup import enable_compilation_cache
from dinloc_jax.localization import stages
from dinloc_jax.localization.mapping import load_map
from dinloc_jax.localization.refine import RefineConfig
from dinloc_jax.rendering.mesh import ColoredMeshRenderer

SUCCESS_M, SUCCESS_DEG = 0.05, 1.0


def _unit(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _errors(R, t, R_gt, t_gt):
    C, C_gt = -np.einsum("nji,nj->ni", R, t), -R_gt.T @ t_gt
    cos = (np.einsum("nij,ij->n", R, R_gt) - 1) / 2
    return np.linalg.norm(C - C_gt, axis=1), np.degrees(np.arccos(np.clip(cos, -1, 1)))


def run(data: Path, map_dir: Path, split: str, queries: int, meters: list[float], degrees: list[float], seed: int,
        progress: bool = True, texture: int = 0) -> dict:
    ds = load(data, check_files=False)
    m = load_map(map_dir)
    renderer = ColoredMeshRenderer(m.mesh_vertices, m.mesh_faces, m.mesh_colors)
    K, size = ds.intrinsics.K, (ds.intrinsics.width, ds.intrinsics.height)
    sp = ds[split]
    views = None
    if texture > 0:
        map_ds = load(m.info["dataset"], splits=("db",), check_files=False)
        views = stages.DatabaseImages(map_ds, [str(n) for n in m.db_names], m.R, m.t).nearest(texture)
    rng = np.random.default_rng(seed)
    cells = [(a, b) for a in meters for b in degrees]
    final_pos = np.zeros((queries, len(cells)))
    final_rot = np.zeros((queries, len(cells)))
    names = sp.names[:: max(1, len(sp.names) // queries)][:queries]
    for qi, name in enumerate(tqdm(names, desc="basin", unit="query", disable=not progress)):
        i = sp.index(name)
        R_gt, t_gt = sp.R[i], sp.t[i]
        C_gt = -R_gt.T @ t_gt
        dirs, axes = _unit(rng, len(cells)), _unit(rng, len(cells))
        R0 = np.stack([Rotation.from_rotvec(np.radians(b) * ax).as_matrix() @ R_gt for (_, b), ax in zip(cells, axes)])
        t0 = -np.einsum("nij,nj->ni", R0, C_gt + np.array([a for a, _ in cells])[:, None] * dirs)
        rgb = ds.read_rgb(split, name)
        out = stages.refine_candidates(renderer, rgb, None, R0, t0, K, size, RefineConfig(), texture_views=views)
        final_pos[qi], final_rot[qi] = _errors(out.R, out.t, R_gt, t_gt)
    ok = (final_pos < SUCCESS_M) & (final_rot < SUCCESS_DEG)
    table = {f"{a:g}m_{b:g}deg": {"success": float(ok[:, c].mean()), "median_m": float(np.median(final_pos[:, c])),
                                  "median_deg": float(np.median(final_rot[:, c]))}
             for c, (a, b) in enumerate(cells)}
    return {"split": split, "queries": len(names), "meters": meters, "degrees": degrees, "cells": table,
            "texture": texture,
            "success_rule": [SUCCESS_M, SUCCESS_DEG]}


def write(result: dict, out: Path) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    meters, degrees = result["meters"], result["degrees"]
    succ = np.array([[result["cells"][f"{a:g}m_{b:g}deg"]["success"] for b in degrees] for a in meters])
    med = np.array([[result["cells"][f"{a:g}m_{b:g}deg"]["median_m"] for b in degrees] for a in meters])
    lines = ["| start error | " + " | ".join(f"{b:g} deg" for b in degrees) + " |",
             "|---|" + "---|" * len(degrees)]
    for r, a in enumerate(meters):
        lines.append(f"| {100 * a:g} cm | " + " | ".join(f"{100 * succ[r, c]:.0f} % ({100 * med[r, c]:.1f} cm)"
                                                         for c in range(len(degrees))) + " |")
    source = f"{result['texture']} database images projected" if result.get("texture") else "mesh colours"
    text = (f"Refinement basin on {result['split']} ({result['queries']} queries, {source}): share ending within "
            f"(5 cm, 1 deg) (median final position error)\n\n" + "\n".join(lines) + "\n")
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, vals, title, fmt in ((axes[0], 100 * succ, "within (5 cm, 1 deg), %", "{:.0f}"),
                                 (axes[1], 100 * med, "median final position error, cm", "{:.1f}")):
        im = ax.imshow(vals, cmap="viridis", origin="lower")
        ax.set_xticks(range(len(degrees)), [f"{b:g}" for b in degrees])
        ax.set_yticks(range(len(meters)), [f"{100 * a:g}" for a in meters])
        ax.set_xlabel("start rotation error (deg)")
        ax.set_ylabel("start position error (cm)")
        ax.set_title(title)
        for r in range(len(meters)):
            for c in range(len(degrees)):
                ax.text(c, r, fmt.format(vals[r, c]), ha="center", va="center", color="w", fontsize=8)
        fig.colorbar(im, ax=ax)
    fig.tight_layout()
    fig.savefig(out / "basin.png", dpi=110)
    plt.close(fig)
    (out / "basin.json").write_text(json.dumps(result, indent=1))
    (out / "basin.md").write_text(text)
    return text


def main(argv: list[str] | None = None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--map", type=Path, required=True)
    ap.add_argument("--split", default="query_static")
    ap.add_argument("--queries", type=int, default=24)
    ap.add_argument("--meters", type=float, nargs="+", default=[0.05, 0.1, 0.2, 0.3, 0.5])
    ap.add_argument("--degrees", type=float, nargs="+", default=[2, 5, 10, 15])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--texture", type=int, default=0,
                    help="database images whose values are projected onto the renders (0: the mesh's colours)")
    ap.add_argument("--out", type=Path, default=Path("out/refine_basin"))
    args = ap.parse_args(argv)
    enable_compilation_cache()
    print(write(run(args.data, args.map, args.split, args.queries, args.meters, args.degrees, args.seed,
                    texture=args.texture), args.out))


if __name__ == "__main__":
    main()
