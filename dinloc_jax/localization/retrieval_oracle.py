"""The retrieval oracle: for a query of a dataset, the database images of the map that see most
of its true view (`geometry.view_overlap` on the ground-truth pose and depth). Run through the
rest of the pipeline (`LocalizeConfig(retrieval="oracle")`, `--retrieval oracle`) it measures the
accuracy better retrieval could reach; it needs the dataset's query depth and poses, so it
exists only in the dataset loop.
"""

from __future__ import annotations

import numpy as np

from dinloc_jax.data.dataset import Dataset, load
from dinloc_jax.geometry.overlap import sample_points, view_overlap
from dinloc_jax.localization.stage_types import Retrieved

DEPTH_STRIDE_PX = 4          # database depth kept every 4 px (160 x 120 at 640 x 480)


class RetrievalOracle:
    """Overlaps of a split's queries with the map's database images (in the map's order).

    `dataset`: the queries' dataset (its `db` split must hold the map's images with depth); the
    database depth is read once, on first use (N x h x w float32, ~100 MB for 1296 images)."""

    def __init__(self, dataset: Dataset, split: str, db_names: list[str]):
        self.ds, self.split, self.db_names = dataset, split, list(db_names)
        self.db_ds = dataset if "db" in dataset.splits else load(dataset.root, splits=("db",), check_files=False)
        self._db: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def _database(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """R (N, 3, 3), t (N, 3), depth (N, h, w) of the map's images, read once."""
        if self._db is None:
            db = self.db_ds["db"]
            at = [db.index(n) for n in self.db_names]
            depth = np.stack([self.db_ds.read_depth("db", n)[::DEPTH_STRIDE_PX, ::DEPTH_STRIDE_PX]
                              for n in self.db_names])
            self._db = (db.R[at], db.t[at], depth)
        return self._db

    def overlaps(self, name: str) -> np.ndarray:
        """(N,) share of query `name`'s true view each database image sees."""
        R_db, t_db, depth_db = self._database()
        sp = self.ds[self.split]
        i = sp.index(name)
        K = self.ds.intrinsics.K
        points = sample_points(K, sp.R[i], sp.t[i], self.ds.read_depth(self.split, name))
        return view_overlap(K, points, R_db, t_db, depth_db, DEPTH_STRIDE_PX)

    def retrieve(self, name: str, k: int) -> Retrieved:
        """The k database images that overlap query `name`'s view most (ties: lower index first);
        `similarity` holds their overlaps."""
        ov = self.overlaps(name)
        order = np.lexsort((np.arange(len(ov)), -ov))[:k]
        return Retrieved(order.astype(np.int64), ov[order].astype(np.float32))
