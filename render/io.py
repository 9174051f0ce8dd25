"""Deterministic writers for the dataset files (PNG via OpenCV, PLY, JSON, pose lists)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from dinloc_jax.geometry.pose import format_pose_line  # noqa: F401  (one writer for pose lines)


def write_rgb(path: Path, rgb: np.ndarray) -> None:
    """(H, W, 3) uint8 RGB -> 8-bit PNG."""
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1])):
        raise OSError(f"could not write {path}")


def write_u16(path: Path, img: np.ndarray) -> None:
    """(H, W) uint16 -> 16-bit PNG."""
    if not cv2.imwrite(str(path), np.ascontiguousarray(img.astype(np.uint16))):
        raise OSError(f"could not write {path}")


def depth_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """z-depth in metres -> uint16 millimetres, 0 = no depth (also beyond 65.535 m)."""
    mm = np.rint(np.asarray(depth_m, np.float64) * 1000.0)
    mm[(mm <= 0) | (mm > 65535) | ~np.isfinite(mm)] = 0
    return mm.astype(np.uint16)


def write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=1, sort_keys=True) + "\n")


def write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Binary little-endian PLY with float32 vertices, optional uint8 RGB, int32 triangles."""
    v = np.asarray(vertices, np.float32)
    f = np.asarray(faces, np.int32)
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(v)}",
              "property float x", "property float y", "property float z"]
    vdt = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        header += ["property uchar red", "property uchar green", "property uchar blue"]
        vdt += [("r", "u1"), ("g", "u1"), ("b", "u1")]
    header += [f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    vert = np.empty(len(v), dtype=vdt)
    vert["x"], vert["y"], vert["z"] = v[:, 0], v[:, 1], v[:, 2]
    if colors is not None:
        c = np.asarray(colors, np.uint8)
        vert["r"], vert["g"], vert["b"] = c[:, 0], c[:, 1], c[:, 2]
    face = np.empty(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"], face["i"] = 3, f
    with open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(vert.tobytes())
        fh.write(face.tobytes())
