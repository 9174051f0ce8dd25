"""Which reference view limits the featuremetric refinement: query poses perturbed from the truth
by a fixed magnitude (random direction and axis) refined, one round, against each reference:
the query's own image and depth at the truth (the method alone), a render of the map mesh at the
true pose and at the start pose (full and half resolution: the pipeline's renders), and the
nearest database RGB-D image (plain, and with the points it sees occluded from the query dropped
by the mesh's depth at the start pose), the render at the start with the colours of the
`--textures` database images nearest it projected onto it (`dinloc_jax.rendering.texturing`, full and half
resolution, only the pixels they see lifted), and the query's own colours on the mesh's depth
(which separates the mesh's colours from its geometry).

    python experiments/refine_references.py --data out/tiny --map out/tiny_map [--split query_static]
        [--queries 12] [--meters 0.1] [--degrees 2] [--levels 0.25 0.5] [--textures 3]
        [--out out/refine_references]

Prints and writes --out/references.md and .json: median final position / rotation error and the
share within 2 cm per reference.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from dinloc_jax.data.dataset import load
from dinloc_jax.geometry.camera import scale_intrinsics
from dinloc_jax.jax_setup import enable_compilation_cache
from dinloc_jax.localization.mapping import load_map
from dinloc_jax.localization.refine import RefineConfig, refine_pose
from dinloc_jax.localization.stages import nearest_views
from dinloc_jax.rendering.mesh import ColoredMeshRenderer
from dinloc_jax.rendering.texturing import project_colours

REFERENCES = ("own image at the truth", "mesh render at the truth", "mesh render at the start",
              "mesh render at the start, half resolution", "nearest database image",
              "nearest database image, occluded points dropped",
              "mesh render at the start, database colours projected",
              "mesh render at the start, half resolution, database colours projected",
              "own colours on the mesh's depth at the truth")


def _grey(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0


def _errors(R, t, R_gt, t_gt) -> tuple[float, float]:
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    cos = (np.trace(R.T @ R_gt) - 1) / 2
    return float(np.linalg.norm(-R.T @ t + R_gt.T @ t_gt)), float(np.degrees(np.arccos(np.clip(cos, -1, 1))))


def drop_occluded(depth: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray, R_q: np.ndarray,
                  t_q: np.ndarray, depth_q: np.ndarray, tolerance_m: float = 0.05) -> np.ndarray:
    """`depth` (H, W) of a reference view (R, t) with 0 where its point is outside the query view
    (R_q, t_q) or behind the query's surface `depth_q` (H, W, z-depth m, e.g. a mesh render) by
    more than `tolerance_m`."""
    H, W = depth_q.shape
    out = depth.copy()
    v, u = np.nonzero(depth > 0)
    z = depth[v, u]
    X = (np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1) - t) @ R
    xq = X @ R_q.T + t_q
    zq = np.where(xq[:, 2] > 1e-3, xq[:, 2], np.nan)
    uq, vq = np.rint(K[0, 0] * xq[:, 0] / zq + K[0, 2]), np.rint(K[1, 1] * xq[:, 1] / zq + K[1, 2])
    inside = np.isfinite(zq) & (uq >= 0) & (uq < W) & (vq >= 0) & (vq < H)
    seen = np.zeros(len(z), bool)
    ui, vi = uq[inside].astype(int), vq[inside].astype(int)
    surface = depth_q[vi, ui]
    seen[inside] = (surface <= 0) | (zq[inside] <= surface + tolerance_m)
    out[v[~seen], u[~seen]] = 0
    return out


def run(data: Path, map_dir: Path, split: str, queries: int, meters: float, degrees: float, levels: tuple,
        seed: int, textures: int = 3, features: str = "intensity", progress: bool = True) -> dict:
    ds = load(data, check_files=False)
    m = load_map(map_dir)
    renderer = ColoredMeshRenderer(m.mesh_vertices, m.mesh_faces, m.mesh_colors)
    K, (W, H) = ds.intrinsics.K, (ds.intrinsics.width, ds.intrinsics.height)
    K_half = scale_intrinsics(K, (W, H), (W // 2, H // 2))
    sp, db = ds[split], ds["db"]
    cfg = replace(RefineConfig(), levels=tuple(levels), features=features)
    kern = jax.jit(lambda *a: refine_pose(*a, cfg=cfg))
    rng = np.random.default_rng(seed)
    names = sp.names[:: max(1, len(sp.names) // queries)][:queries]
    errors: dict[str, list] = {r: [] for r in ("start", *REFERENCES)}
    seen_share: list[float] = []
    for name in tqdm(names, desc="references", unit="query", disable=not progress):
        i = sp.index(name)
        R_gt, t_gt = sp.R[i], sp.t[i]
        C = -R_gt.T @ t_gt
        d, ax = rng.normal(size=3), rng.normal(size=3)
        R0 = Rotation.from_rotvec(np.radians(degrees) * ax / np.linalg.norm(ax)).as_matrix() @ R_gt
        t0 = -R0 @ (C + meters * d / np.linalg.norm(d))
        q = _grey(ds.read_rgb(split, name))
        rgb_gt, dep_gt, _ = renderer.render_views(K, [(R_gt, t_gt)], W, H)
        rgb_0, dep_0, _ = renderer.render_views(K, [(R0, t0)], W, H)
        rgb_h, dep_h, _ = renderer.render_views(K_half, [(R0, t0)], W // 2, H // 2)
        # Nearest to the truth by position plus 2 cm a degree of viewing direction (a sweep's cutouts share a centre).
        j = int(nearest_views(db.R, db.t, R_gt, t_gt, 1)[0])
        # Texture from the database views nearest the start pose (as the pipeline does).
        tex_views = nearest_views(db.R, db.t, R0, t0, textures)
        tex = [(ds.read_rgb("db", db.names[k]), ds.read_depth("db", db.names[k]), db.R[k], db.t[k])
               for k in tex_views]
        tex_rgb, tex_dep = np.stack([a[0] for a in tex]).astype(np.float32), np.stack([a[1] for a in tex])
        tex_R, tex_t = np.stack([a[2] for a in tex]), np.stack([a[3] for a in tex])

        def textured(rgb, dep, K_r):
            out, seen = project_colours(rgb.astype(np.float32), dep, K_r, R0, t0, tex_rgb, tex_dep, K, tex_R, tex_t)
            seen_share.append(float(np.mean(np.asarray(seen)[dep > 0])))
            return _grey(np.clip(np.rint(np.asarray(out)), 0, 255).astype(np.uint8)), np.where(seen, dep, 0.0)
        db_grey, db_depth = _grey(ds.read_rgb("db", db.names[j])), ds.read_depth("db", db.names[j])
        refs = {REFERENCES[0]: (q, ds.read_depth(split, name), K, R_gt, t_gt),
                REFERENCES[1]: (_grey(rgb_gt[0]), dep_gt[0], K, R_gt, t_gt),
                REFERENCES[2]: (_grey(rgb_0[0]), dep_0[0], K, R0, t0),
                REFERENCES[3]: (_grey(rgb_h[0]), dep_h[0], K_half, R0, t0),
                REFERENCES[4]: (db_grey, db_depth, K, db.R[j], db.t[j]),
                REFERENCES[5]: (db_grey, drop_occluded(db_depth, K, db.R[j], db.t[j], R0, t0, dep_0[0]), K,
                                db.R[j], db.t[j]),
                REFERENCES[6]: (*textured(rgb_0[0], dep_0[0], K), K, R0, t0),
                REFERENCES[7]: (*textured(rgb_h[0], dep_h[0], K_half), K_half, R0, t0),
                REFERENCES[8]: (q, dep_gt[0], K, R_gt, t_gt)}
        errors["start"].append(_errors(R0, t0, R_gt, t_gt))
        f32 = lambda a: jnp.asarray(a, jnp.float32)          # noqa: E731
        for key, (g, dep, K_r, R_r, t_r) in refs.items():
            out = kern(f32(R0), f32(t0), f32(K), f32(q), jnp.ones(q.shape, bool), f32(g), f32(dep), f32(K_r),
                       f32(R_r), f32(t_r))
            errors[key].append(_errors(out.R, out.t, R_gt, t_gt))
    rows = {}
    for key, e in errors.items():
        e = np.asarray(e)
        rows[key] = {"median_m": float(np.median(e[:, 0])), "median_deg": float(np.median(e[:, 1])),
                     "within_2cm": float(np.mean(e[:, 0] < 0.02))}
    return {"split": split, "queries": len(names), "start": [meters, degrees], "levels": list(levels),
            "features": features, "rows": rows,
            "textured_share_median": float(np.median(seen_share)),
            "per_query": {k: np.asarray(e).tolist() for k, e in errors.items()}, "seen_share": seen_share}


def write(result: dict, out: Path) -> str:
    out.mkdir(parents=True, exist_ok=True)
    m, d = result["start"]
    lines = [f"Refinement against each reference ({result['queries']} {result['split']} queries, start "
             f"{100 * m:g} cm / {d:g} deg, levels {', '.join(f'{s:g}' for s in result['levels'])}, one round)", "",
             "| reference view | median final error | within 2 cm |", "|---|---|---|"]
    for key, r in result["rows"].items():
        lines.append(f"| {key} | {100 * r['median_m']:.1f} cm, {r['median_deg']:.2f} deg | "
                     f"{100 * r['within_2cm']:.0f} % |")
    text = "\n".join(lines) + "\n"
    (out / "references.json").write_text(json.dumps(result, indent=1))
    (out / "references.md").write_text(text)
    return text


def main(argv: list[str] | None = None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--map", type=Path, required=True)
    ap.add_argument("--split", default="query_static")
    ap.add_argument("--queries", type=int, default=12)
    ap.add_argument("--meters", type=float, default=0.1)
    ap.add_argument("--degrees", type=float, default=2.0)
    ap.add_argument("--levels", type=float, nargs="+", default=list(RefineConfig().levels))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--textures", type=int, default=3, help="database images whose colours are projected")
    ap.add_argument("--features", default="intensity", help="dense features: intensity | dsift")
    ap.add_argument("--out", type=Path, default=Path("out/refine_references"))
    args = ap.parse_args(argv)
    enable_compilation_cache()
    print(write(run(args.data, args.map, args.split, args.queries, args.meters, args.degrees, tuple(args.levels),
                    args.seed, args.textures, args.features), args.out))


if __name__ == "__main__":
    main()
