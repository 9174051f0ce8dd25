"""7-Scenes against a second reference: the SfM pseudo ground truth of Brachmann et al. ("On the
Limits of Pseudo Ground Truth in Visual Camera Re-localisation", ICCV 2021), beside the dataset's
own KinectFusion (D-SLAM) poses, on the tune / test splits of `real_protocol.py`.

    python experiments/sevenscenes_reference.py --poses redkitchen_train.txt [--out out/real_protocol]

`--poses`: `pgt/sfm/7scenes/redkitchen_train.txt` of github.com/tsattler/visloc_pseudo_gt_limitations
(the shared sample is `seq-01`, frames 150-199; the file is the dataset's derivative under its
licence, so it is not shipped here). With it, map and queries carry the SfM poses (`dinloc convert
7scenes --poses FILE --poses-sequence seq-01`, colour f = the file's 525.505) and are evaluated
against them; the registration is chosen on `tune` by real_protocol's rule (kinect: depth moved
into the colour camera by the extrinsics, the model that fits colour-camera poses; focal: by the
focal lengths only). Also printed: how far the two references disagree on the relative rotation
between each query and its nearest map frame (the dataset's rotation minus the SfM one, as a share
of the SfM one). Writes OUT/reference.md; the runs are cached beside real_protocol's.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import real_protocol as rp  # noqa: E402

from dinloc_jax.data.pose_files import read_reference_poses  # noqa: E402
from dinloc_jax.data.sevenscenes import sevenscenes_frames  # noqa: E402

SEQUENCE = "seq-01"
SETTINGS = ("inloc (default: tolerance 0.005)",
            "inloc --refine, dsift features, tolerance 0.01, global retrieval (--preset real)")


def rotation_disagreement(poses: Path) -> list[tuple[str, str, float, float]]:
    """(split, query, SfM rotation to the nearest map frame (deg), dataset's minus SfM's (deg))."""
    frames = sevenscenes_frames(rp.SHARED / "sevenscenes_redkitchen_sample")
    sfm = read_reference_poses(poses, SEQUENCE)
    half = rp.SEVEN_HALF
    rows = []
    for split, queries, db in (("tune", frames[half:], frames[:half]), ("test", frames[:half], frames[half:])):
        for q in queries:
            m = min(db, key=lambda f: np.linalg.norm(f.C - q.C))
            angle = {}
            for name, Rq, Rm in (("dataset", q.R_cw, m.R_cw), ("sfm", sfm[q.name].R_cw, sfm[m.name].R_cw)):
                c = np.clip((np.trace(Rq.T @ Rm) - 1) / 2, -1.0, 1.0)
                angle[name] = float(np.degrees(np.arccos(c)))
            rows.append((split, q.name, angle["sfm"], angle["dataset"] - angle["sfm"]))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--poses", type=Path, required=True, help="the SfM pseudo ground truth file (see above)")
    ap.add_argument("--out", type=Path, default=Path("out/real_protocol"))
    ap.add_argument("--localize", nargs="+", default=list(SETTINGS), choices=list(rp.LOCALIZE))
    args = ap.parse_args(argv)
    from tqdm import tqdm

    if not args.poses.is_file():
        ap.error(f"--poses {args.poses}: no such file")
    sfm = {"SfM pseudo ground truth, depth by the Kinect extrinsics": "kinect",
           "SfM pseudo ground truth, depth by the focal lengths": "focal"}
    for name, registration in sfm.items():
        rp.CONVERTERS["7scenes"][name] = {"registration": registration, "poses": str(args.poses.resolve()),
                                          "poses_sequence": SEQUENCE, "colour_focal": None}
    dataset_poses = next(iter(rp.CONVERTERS["7scenes"]))         # real_protocol's default converter
    splits = ["tune", "test"]
    chosen = max(sfm, key=lambda c: rp._rank([rp.run_one("7scenes", "tune", c, args.localize[0], args.out)]))
    results = {}
    for c in tqdm([dataset_poses, chosen], desc="references", unit="reference"):
        for loc in args.localize:
            results[f"{c} + {loc}"] = {s: rp.run_one("7scenes", s, c, loc, args.out) for s in splits}
    regs = {c: {s: rp.run_one("7scenes", s, c, args.localize[0], args.out) for s in splits} for c in sfm}
    dis = rotation_disagreement(args.poses)
    share = [d / a for _, _, a, d in dis if a > 5.0]
    report = ["# 7-Scenes against the SfM pseudo ground truth\n",
              f"Registration with the SfM poses chosen on tune: {chosen}.\n",
              "## Registration (SfM poses, default localization)\n", rp.format_rows(regs, splits, chosen) + "\n",
              "## Each reference, each setting (rates against that reference)\n",
              rp.format_rows(results, splits, None) + "\n",
              "## The references disagree\n",
              f"Rotation from each query to its nearest map frame, the dataset's minus the SfM one, for the "
              f"{len(share)} queries turned more than 5 deg from it: median {100 * np.median(share):+.1f} % of the "
              f"SfM rotation (range {100 * min(share):+.1f} .. {100 * max(share):+.1f} %).\n",
              "| split | query | SfM rotation to the nearest map frame (deg) | dataset minus SfM (deg) |",
              "|---|---|---|---|"]
    report += [f"| {s} | {q} | {a:.2f} | {d:+.2f} |" for s, q, a, d in dis if a > 5.0]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "reference.md").write_text("\n".join(report) + "\n")
    print("\n".join(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
