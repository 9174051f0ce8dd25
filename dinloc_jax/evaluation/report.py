"""`dinloc report`: a static HTML page of one localization run that opens offline from the disk.

    DIR/index.html   summary table with 95 % intervals, the cumulative curves, a sortable and
                     filterable table of the queries, a 3D view of the map, and per query: the
                     photo with its dynamic (red) and unknown (yellow) masks, the selected
                     candidate's render at the estimated pose beside it and blended with it,
                     the render at the true pose, errors, inliers, every verified candidate's
                     score and error, the failure reason where there is one
    DIR/img/         JPEG images (half the query size at most 400 px wide)
    DIR/plotly.min.js  the 3D viewer (plotly's bundle, written from the installed package)
    DIR/eval/        evaluate's table, metrics and curves for this results file

Everything the page references lives in DIR (tested).
"""

from __future__ import annotations

import html
import json
import warnings
from pathlib import Path

import numpy as np

from dinloc_jax.data.dataset import load
from dinloc_jax.evaluation.evaluate import THRESHOLDS, EvaluateError, evaluate, pose_errors, read_results, threshold_key
from dinloc_jax.geometry.camera import scale_intrinsics
from dinloc_jax.localization.mapping import load_map
from dinloc_jax.localization.records import read_records
from dinloc_jax.masks import criteria as masks
from dinloc_jax.masks.segmenters import OracleSegmenter, SegmentationError, segment_compact
from dinloc_jax.rendering.mesh import ColoredMeshRenderer

REPORT_WIDTH = 400          # px, the largest image width in the report
POINTS_3D = 25_000          # map points shown in the 3D view


def build_report(results: str | Path, map_root: str | Path, dataset_root: str | Path, split: str, out: str | Path,
                 *, label: str | None = None, seed: int = 0, progress: bool = True) -> Path:
    """Writes the report of `results` (a `localize` results file; its `.jsonl` records are used
    when present) into `out`; returns the path of index.html."""
    import cv2
    from tqdm import tqdm


    results, out = Path(results), Path(out)
    label = label or results.name.removesuffix(".txt")
    poses = read_results(results)
    jsonl = results.with_name(results.name + ".jsonl")
    if not jsonl.exists():
        warnings.warn(f"{jsonl}: no per-query records beside the results: the report shows the poses only")
    records = read_records(jsonl, strict=True)
    if jsonl.exists() and len(set(poses) - set(records)):
        warnings.warn(f"{jsonl}: no record for {len(set(poses) - set(records))} of the {len(poses)} localized queries "
                      f"(those show the pose only)")
    ds = load(dataset_root, splits=(split,), check_files=False)
    sp = ds[split]
    unknown = sorted(set(poses) - set(sp.names))
    if unknown:
        raise EvaluateError(f"{results}: {len(unknown)} poses for names not in split {split!r} of {ds.root} "
                            f"(first: {unknown[0]})")
    map_ = load_map(map_root)
    (out / "img").mkdir(parents=True, exist_ok=True)
    ev = evaluate([results], dataset_root, split, out / "eval", labels=[label], seed=seed)
    pos, rot = pose_errors(poses, sp.names, sp.R, sp.t)
    renderer = ColoredMeshRenderer(map_.mesh_vertices, map_.mesh_faces, map_.mesh_colors)
    W, H = ds.intrinsics.width, ds.intrinsics.height
    w = min(REPORT_WIDTH, W // 2)
    h = int(round(H * w / W))
    K_s = scale_intrinsics(ds.intrinsics.K, (W, H), (w, h))
    seg = OracleSegmenter()
    queries = []
    for i, name in enumerate(tqdm(sp.names, desc="report", unit="query", disable=not progress)):
        rec = records.get(name)
        full = ds.read_rgb(split, name)
        photo = cv2.resize(full, (w, h), interpolation=cv2.INTER_AREA)
        try:
            inst, cat = segment_compact(seg, ds, split, name, full, masks.NUM_INSTANCES)
            overlay = _mask_overlay(photo, cv2.resize(inst, (w, h), interpolation=cv2.INTER_NEAREST), cat)
        except SegmentationError:
            overlay = photo
        views = [(sp.R[i], sp.t[i])] + ([poses[name]] if name in poses else [])
        rgb, _, valid = renderer.render_views(K_s, views, w, h)
        files = {"photo": _save(out, f"{name}_photo.jpg", overlay), "truth": _save(out, f"{name}_truth.jpg", rgb[0])}
        if name in poses:
            files["estimate"] = _save(out, f"{name}_estimate.jpg", rgb[1])
            blend = np.where(valid[1][..., None], (photo.astype(np.float32) + rgb[1]) / 2, photo).astype(np.uint8)
            files["blend"] = _save(out, f"{name}_blend.jpg", blend)
        queries.append(_query_entry(name, i, rec, pos[i], rot[i], files, sp))
    points = _map_points(map_)
    cameras = {"db": -np.einsum("nji,nj->ni", map_.R, map_.t),
               "truth": sp.centers,
               "estimate": np.array([(-poses[n][0].T @ poses[n][1]) if n in poses else [np.nan] * 3 for n in sp.names])}
    _write_plotly(out)
    page = _page(label, split, ds.root, ev, queries, points, cameras, sp.names)
    index = out / "index.html"
    tmp = index.with_suffix(".tmp")
    tmp.write_text(page)
    tmp.replace(index)
    return index


def _mask_overlay(photo: np.ndarray, inst: np.ndarray, category: np.ndarray) -> np.ndarray:
    """Dynamic masks tinted red, unknown yellow, with their outlines."""
    import cv2

    cat = category[inst]
    out = photo.astype(np.float32)
    for value, colour in ((masks.DYNAMIC, (255, 40, 40)), (masks.UNKNOWN, (255, 210, 0))):
        m = (cat == value) & (inst > 0)
        out[m] = 0.55 * out[m] + 0.45 * np.array(colour, np.float32)
        edges = cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
        out[edges] = colour
    return out.astype(np.uint8)


def _save(out: Path, name: str, rgb: np.ndarray) -> str:
    import cv2

    rel = f"img/{name}"
    cv2.imwrite(str(out / rel), np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, 80])
    return rel


def _query_entry(name, index, rec, pos, rot, files, sp) -> dict:

    cands = []
    if rec is not None and rec.candidates:
        cp, cr = pose_errors({j: (np.asarray(c.R), np.asarray(c.t)) for j, c in enumerate(rec.candidates)},
                             list(range(len(rec.candidates))), np.repeat(sp.R[index][None], len(rec.candidates), 0),
                             np.repeat(sp.t[index][None], len(rec.candidates), 0))
        cands = [{"db": c.db, "inliers": c.inliers, "score": c.error, "pos": float(cp[j]), "rot": float(cr[j]),
                  "selected": rec.selected == j} for j, c in enumerate(rec.candidates)]
    failure = (rec.failure or "") if rec is not None else ""
    reason = (rec.reason or "") if rec is not None else ("no record" if not np.isfinite(pos) else "")
    return {"name": name, "pos": float(pos), "rot": float(rot), "inliers": rec.num_inliers if rec else None,
            "failure": failure, "reason": reason, "files": files, "candidates": cands,
            "retrieved": rec.retrieved if rec else []}


def _map_points(map_) -> dict:
    rng = np.random.default_rng(0)
    v = np.asarray(map_.mesh_vertices)
    idx = rng.choice(len(v), min(POINTS_3D, len(v)), replace=False) if len(v) else np.zeros(0, int)
    c = np.asarray(map_.mesh_colors)[idx]
    return {"xyz": np.round(v[idx], 3), "rgb": [f"rgb({r},{g},{b})" for r, g, b in c]}


def _write_plotly(out: Path) -> None:
    from plotly.offline import get_plotlyjs

    path = out / "plotly.min.js"
    if not path.exists():
        path.write_text(get_plotlyjs())


def _score(x: float | None) -> str:
    return "–" if x is None else f"{x:.4f}"


def _fmt(x: float, digits: int) -> str:
    return f"{x:.{digits}f}" if np.isfinite(x) else "–"


def _summary_html(ev: dict) -> str:

    rows = []
    for label, r in ev["rows"].items():
        cells = "".join(f"<td>{r[threshold_key(d, a)]['recall']:.1f} [{r[threshold_key(d, a)]['ci95'][0]:.1f}, "
                        f"{r[threshold_key(d, a)]['ci95'][1]:.1f}]</td>" for d, a in THRESHOLDS)
        rows.append(f"<tr><td>{html.escape(label)}</td><td>{r['queries']}</td><td>{r['localized']}</td>{cells}"
                    f"<td>{r['median_position_m']:.3f}</td><td>{r['median_rotation_deg']:.2f}</td></tr>")
    head = "".join(f"<th>{d:g} m, {a:g}&deg; [95 % CI]</th>" for d, a in THRESHOLDS)
    return (f"<table class='summary'><tr><th>method</th><th>queries</th><th>localized</th>{head}"
            f"<th>median pos. (m)</th><th>median rot. (&deg;)</th></tr>{''.join(rows)}</table>")


def _query_html(q: dict) -> str:
    f = q["files"]
    imgs = [("photo, dynamic (red) / unknown (yellow) masks", f["photo"])]
    if "estimate" in f:
        imgs += [("render at the estimated pose", f["estimate"]), ("photo + render, blended", f["blend"])]
    imgs.append(("render at the true pose", f["truth"]))
    figs = "".join(f"<figure><img src='{html.escape(src)}' loading='lazy' alt='{html.escape(cap)}'>"
                   f"<figcaption>{html.escape(cap)}</figcaption></figure>" for cap, src in imgs)
    status = (f"<p class='fail'>not localized: [{html.escape(q['failure'])}] {html.escape(q['reason'])}</p>"
              if not np.isfinite(q["pos"]) else
              f"<p>position error <b>{q['pos']:.3f} m</b>, rotation error <b>{q['rot']:.2f}&deg;</b>, "
              f"inliers {q['inliers']}</p>")
    cand = ""
    if q["candidates"]:
        rows = "".join(f"<tr class='{'sel' if c['selected'] else ''}'><td>{j}</td><td>{html.escape(c['db'])}</td>"
                       f"<td>{c['inliers']}</td><td>{_score(c['score'])}</td>"
                       f"<td>{_fmt(c['pos'], 3)}</td><td>{_fmt(c['rot'], 2)}</td></tr>"
                       for j, c in enumerate(q["candidates"]))
        cand = ("<details><summary>verified candidates (selected in bold)</summary><table class='cands'><tr><th>#</th>"
                "<th>database image</th><th>inliers</th><th>score (lower = better)</th><th>pos. err (m)</th>"
                f"<th>rot. err (&deg;)</th></tr>{rows}</table></details>")
    return (f"<section id='q-{html.escape(q['name'])}'><h3>{html.escape(q['name'])}</h3>{status}"
            f"<div class='row'>{figs}</div>{cand}</section>")


def _index_rows(queries: list[dict]) -> str:
    rows = []
    for q in queries:
        ok = np.isfinite(q["pos"])
        status = "ok" if ok and q["pos"] <= 0.25 and q["rot"] <= 10 else ("failed" if not ok else "miss")
        rows.append(f"<tr data-status='{status}'><td><a href='#q-{html.escape(q['name'])}'>{html.escape(q['name'])}"
                    f"</a></td><td data-v='{q['pos'] if ok else 1e9}'>{_fmt(q['pos'], 3)}</td>"
                    f"<td data-v='{q['rot'] if ok else 1e9}'>{_fmt(q['rot'], 2)}</td>"
                    f"<td data-v='{q['inliers'] or 0}'>{q['inliers'] if q['inliers'] is not None else '–'}</td>"
                    f"<td>{status}</td><td>{html.escape(q['failure'])}</td></tr>")
    return "".join(rows)


def _plot_json(points: dict, cameras: dict, names: list[str]) -> str:
    def trace(xyz, **kw):
        xyz = np.asarray(xyz, float)
        return {"type": "scatter3d", "x": _nan_list(xyz[:, 0]), "y": _nan_list(xyz[:, 1]),
                "z": _nan_list(xyz[:, 2]), **kw}

    segs = []
    for a, b in zip(cameras["truth"], cameras["estimate"]):
        if np.all(np.isfinite(b)):
            segs += [a, b, [np.nan] * 3]
    data = [trace(points["xyz"], mode="markers", name="map (mesh vertices)", hoverinfo="skip",
                  marker={"size": 1.5, "color": points["rgb"]}),
            trace(cameras["db"], mode="markers", name="database cameras", marker={"size": 2, "color": "#888"}),
            trace(cameras["truth"], mode="markers", name="query, true", text=names,
                  marker={"size": 4, "color": "#1a9850"}),
            trace(cameras["estimate"], mode="markers", name="query, estimated", text=names,
                  marker={"size": 4, "color": "#d73027", "symbol": "diamond"})]
    if segs:
        data.append(trace(np.array(segs), mode="lines", name="error", line={"color": "#d73027", "width": 2}))
    layout = {"height": 620, "margin": {"l": 0, "r": 0, "t": 0, "b": 0},
              "scene": {"aspectmode": "data"}, "legend": {"x": 0, "y": 1}}
    return json.dumps({"data": data, "layout": layout})


def _nan_list(a: np.ndarray) -> list:
    return [None if not np.isfinite(v) else round(float(v), 3) for v in a]


_STYLE = """
body{font-family:system-ui,sans-serif;margin:1.5em;max-width:1750px;color:#222}
table{border-collapse:collapse;font-size:13px}td,th{border:1px solid #ccc;padding:3px 7px;text-align:right}
th{background:#f2f2f2;cursor:pointer}td:first-child{text-align:left}
section{border-top:1px solid #ddd;margin-top:1.2em;padding-top:.4em}
.row{display:flex;gap:6px;flex-wrap:wrap}figure{margin:0}
figure img{display:block;border:1px solid #ccc;width:min(23vw,400px)}
figcaption{font-size:12px;color:#555}.fail{color:#b30000}tr.sel td{font-weight:bold}
#queries{max-height:420px;overflow:auto;display:inline-block}
"""

_SCRIPT = """
function sortBy(col){const t=document.getElementById('qtable');const rows=[...t.tBodies[0].rows];
 const asc=t.dataset.col==col?-(+t.dataset.dir):1;t.dataset.col=col;t.dataset.dir=asc;
 rows.sort((a,b)=>{const x=a.cells[col],y=b.cells[col];const u=x.dataset.v,v=y.dataset.v;
  return asc*(u!==undefined?(+u)-(+v):x.textContent.localeCompare(y.textContent));});
 rows.forEach(r=>t.tBodies[0].appendChild(r));}
function applyFilter(){const s=document.getElementById('status').value;const q=document.getElementById('find').value;
 const maxp=parseFloat(document.getElementById('minerr').value||'0');
 for(const r of document.getElementById('qtable').tBodies[0].rows){const name=r.cells[0].textContent;
  const p=parseFloat(r.cells[1].dataset.v);const show=(s=='all'||r.dataset.status==s)&&name.includes(q)&&p>=maxp;
  r.style.display=show?'':'none';const sec=document.getElementById('q-'+name);if(sec)sec.style.display=show?'':'none';}}
// index.html?only=NAME shows that query's section alone (a link to one query, or a screenshot of it)
const only=new URLSearchParams(location.search).get('only');
if(only){for(const e of document.body.children){if(e.id!=='q-'+only&&e.tagName!=='SCRIPT')e.style.display='none';}
 const sec=document.getElementById('q-'+only);if(sec)sec.querySelectorAll('details').forEach(d=>d.open=true);}
"""


def _page(label, split, root, ev, queries, points, cameras, names) -> str:
    n_ok = sum(1 for q in queries if np.isfinite(q["pos"]))
    return f"""<!doctype html><html><head><meta charset="utf-8"><title>dinloc report: {html.escape(label)}</title>
<style>{_STYLE}</style><script src="plotly.min.js"></script></head><body>
<h1>dinloc report: {html.escape(label)} on {html.escape(split)}</h1>
<p>dataset <code>{html.escape(str(root))}</code>; {len(queries)} queries, {n_ok} localized.
<a href="eval/table.md">table.md</a> · <a href="eval/metrics.json">metrics.json</a></p>
<h2>Summary</h2>{_summary_html(ev)}
<p><img src="eval/curves.png" alt="cumulative error curves" style="max-width:900px"></p>
<h2>Queries</h2>
<p>show <select id="status" onchange="applyFilter()"><option>all</option>
<option value="ok">ok (0.25 m, 10&deg;)</option><option value="miss">miss</option>
<option value="failed">failed</option></select>
name contains <input id="find" oninput="applyFilter()" size="12">
position error &ge; <input id="minerr" oninput="applyFilter()" size="5"> m · click a column to sort</p>
<div id="queries"><table id="qtable"><thead><tr><th onclick="sortBy(0)">query</th>
<th onclick="sortBy(1)">pos. err (m)</th><th onclick="sortBy(2)">rot. err (&deg;)</th>
<th onclick="sortBy(3)">inliers</th><th onclick="sortBy(4)">status</th>
<th onclick="sortBy(5)">failure</th></tr></thead><tbody>{_index_rows(queries)}</tbody></table></div>
<h2>Map, database cameras, true and estimated query cameras</h2><div id="map3d"></div>
<script>const fig={_plot_json(points, cameras, names)};Plotly.newPlot('map3d',fig.data,fig.layout);</script>
<h2>Per query</h2>{''.join(_query_html(q) for q in queries)}
<script>{_SCRIPT}</script></body></html>
"""
