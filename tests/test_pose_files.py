"""Reference poses in COLMAP's image convention (`data.pose_files`) and `dinloc convert 7scenes
--poses`: random (non-unit quaternion) poses written and read back in float64, the sequence
filter, bad lines naming the file and line, and the converted dataset carrying the file's poses."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dinloc_jax.data.convert import ConvertError
from dinloc_jax.data.dataset import load
from dinloc_jax.data.pose_files import read_reference_poses
from dinloc_jax.data.sevenscenes import convert_7scenes, sevenscenes_frames

from conftest import SHARED

SEVEN = SHARED / "data" / "sevenscenes_redkitchen_sample"


def _line(rgb_file: str, R_cw: np.ndarray, C: np.ndarray, f: float | None, scale: float = 1.0) -> str:
    """One line in the file's convention (world-to-camera, scalar-first quaternion) from R_cw, C."""
    R_wc = R_cw.T
    x, y, z, w = Rotation.from_matrix(R_wc).as_quat()
    t = -R_wc @ C
    values = [scale * w, scale * x, scale * y, scale * z, *t] + ([f] if f is not None else [])
    return rgb_file + " " + " ".join(f"{v:.17g}" for v in values)


def test_random_poses_read_back(tmp_path, seed):
    rng = np.random.default_rng(seed)
    R = Rotation.random(6, random_state=rng).as_matrix()
    C = rng.uniform(-5.0, 5.0, (6, 3))
    lines = [_line(f"seq-0{1 + i % 2}/frame-{i:06d}.color.png", R[i], C[i], 525.5 + i, rng.uniform(0.2, 5.0))
             for i in range(6)]
    path = tmp_path / "poses.txt"
    path.write_text("# comment\n\n" + "\n".join(lines) + "\n")
    table = read_reference_poses(path, "seq-01")
    assert sorted(table) == ["frame-000000", "frame-000002", "frame-000004"]
    for i in (0, 2, 4):
        p = table[f"frame-{i:06d}"]
        assert np.allclose(p.R_cw, R[i], atol=1e-12) and np.allclose(p.C, C[i], atol=1e-9) and p.f == 525.5 + i
    assert len(read_reference_poses(path)) == 6            # names differ across the two sequences here


def test_bad_pose_files_name_the_file_and_line(tmp_path):
    path = tmp_path / "p.txt"
    with pytest.raises(ConvertError, match="no such file"):
        read_reference_poses(path)
    good = _line("seq-01/frame-000001.color.png", np.eye(3), np.zeros(3), None)
    for bad, message in [("seq-01/frame-000002.color.png 1 0 0 0 1 2", "line 2"),
                         ("seq-01/frame-000002.color.png 0 0 0 0 1 2 3", "line 2"),
                         ("seq-01/frame-000002.color.png 1 0 0 0 1 2 nan", "line 2"),
                         ("seq-01/frame-000002.color.png a b c d e f g", "line 2"),
                         ("seq-02/frame-000001.color.png 1 0 0 0 1 2 3", "lines 1 and 2")]:
        path.write_text(good + "\n" + bad + "\n")
        with pytest.raises(ConvertError, match=message) as e:
            read_reference_poses(path)
        assert str(path) in str(e.value)
    path.write_text(good + "\n")
    with pytest.raises(ConvertError, match="no pose lines for sequence 'seq-09'"):
        read_reference_poses(path, "seq-09")


@pytest.mark.shared_data
def test_convert_7scenes_with_reference_poses(tmp_path, seed):
    """The dataset's poses are the file's (here the sample's own poses turned and shifted by a random
    rigid motion), its colour focal length the file's f; bad combinations name the option."""
    rng = np.random.default_rng(seed)
    frames = sevenscenes_frames(SEVEN)[:10]
    G = Rotation.random(random_state=rng).as_matrix()
    s = rng.uniform(-1.0, 1.0, 3)
    lines = [_line(f"seq-01/{f.name}.color.png", G @ f.R_cw, G @ f.C + s, 530.25) for f in frames]
    lines.append(_line("seq-02/frame-000150.color.png", np.eye(3), np.zeros(3), 999.0))   # another sequence
    path = tmp_path / "pgt.txt"
    path.write_text("\n".join(lines) + "\n")
    convert_7scenes(SEVEN, tmp_path / "7s", query_blocks=5, frames=10, registration="kinect", poses=path,
                    poses_sequence="seq-01", progress=False)
    ds = load(tmp_path / "7s")
    assert ds.intrinsics.fx == 530.25
    for split in ("db", "query"):
        for name, R_wc, C in zip(ds[split].names, ds[split].R, ds[split].centers):
            f = next(fr for fr in frames if fr.name == name)
            assert np.allclose(R_wc.T, G @ f.R_cw, atol=1e-9) and np.allclose(C, G @ f.C + s, atol=1e-6)
    with pytest.raises(ConvertError, match="--registration kinect"):
        convert_7scenes(SEVEN, tmp_path / "x", frames=10, registration="kinect-poses", poses=path,
                        poses_sequence="seq-01", progress=False)
    path.write_text("\n".join(lines[:5]) + "\n")
    with pytest.raises(ConvertError, match=f"no pose for {frames[5].name}"):
        convert_7scenes(SEVEN, tmp_path / "y", frames=10, registration="kinect", poses=path, progress=False)
