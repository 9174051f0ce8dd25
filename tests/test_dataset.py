"""The dataset reader rejects malformed folders with a message naming the file."""

from __future__ import annotations

import shutil

import pytest

from dinloc_jax.data import dataset as dsm


@pytest.fixture()
def copy(tiny_dataset, tmp_path):
    dst = tmp_path / "ds"
    shutil.copytree(tiny_dataset, dst)
    return dst


def test_loads_generated_dataset(tiny_dataset):
    ds = dsm.load(tiny_dataset)
    rgb = ds.read_rgb("db", ds["db"].names[0])
    assert rgb.shape == (180, 320, 3)
    ids, table = ds.read_instances("query_dynamic", ds["query_dynamic"].names[0])
    assert ids.shape == (180, 320)


@pytest.mark.parametrize("breakage, message", [
    (lambda d: (d / "intrinsics.json").unlink(), "intrinsics.json"),
    (lambda d: (d / "intrinsics.json").write_text("{bad"), "intrinsics.json"),
    (lambda d: (d / "classes.json").write_text('{"person": "walking"}'), "classes.json"),
    (lambda d: (d / "db" / "poses.txt").write_text("s000 1 0 0\n"), "poses.txt:1"),
    (lambda d: (d / "db" / "poses.txt").write_text("s000 2 0 0 0 0 0 0\n"), "unit quaternion"),
    (lambda d: next((d / "db" / "rgb").iterdir()).unlink(), "missing image"),
])
def test_malformed_dataset_is_rejected(copy, breakage, message):
    breakage(copy)
    with pytest.raises(dsm.DatasetError, match=message):
        dsm.load(copy)


def test_unreadable_image_names_file(copy):
    ds = dsm.load(copy)
    name = ds["db"].names[0]
    (copy / "db" / "depth" / f"{name}.png").write_bytes(b"garbage")
    with pytest.raises(dsm.DatasetError, match=f"{name}.png"):
        ds.read_depth("db", name)


def test_missing_folder():
    with pytest.raises(dsm.DatasetError, match="does not exist"):
        dsm.load("/nonexistent/dataset")


@pytest.mark.parametrize("dtype", ["uint8", "uint16", "int32", "int64", "uint32"])
def test_instance_ids_equal_numpy_unique(dtype, seed):
    """The bincount route and its fall-backs (negative ids, ids >= 2^20, empty, non-integer) give
    np.unique's values and dtype."""
    import numpy as np

    rng = np.random.default_rng(seed)
    hi = {"uint8": 255, "uint16": 65535}.get(dtype, 1 << 21)
    images = [rng.integers(0, min(hi, 40), (37, 53)), rng.integers(0, hi, (37, 53)), np.zeros((5, 4)),
              np.zeros((0, 3)), np.full((3, 3), 9)]
    if dtype.startswith("int"):
        images.append(rng.integers(-5, 5, (37, 53)))
    for image in images:
        a = image.astype(dtype)
        got = dsm.instance_ids(a)
        np.testing.assert_array_equal(got, np.unique(a))
        assert got.dtype == np.unique(a).dtype
    floats = rng.uniform(0, 3, (4, 4)).round()
    np.testing.assert_array_equal(dsm.instance_ids(floats), np.unique(floats))
