"""Shape and image distances between an achieved state and a goal.

Chamfer distance, both forms summing the two directional means (not averaging them):

    squared (the paper's form, PyTorch3D's default):
        CD2(A, B) = mean_{a in A} min_{b in B} ||a - b||^2 + mean_{b in B} min_{a in A} ||a - b||^2
    mean-L2 (RoboCraft's and DINO-WM's form; their code returns `dis_xy + dis_yx`):
        CD1(A, B) = mean_{a in A} min_{b in B} ||a - b||   + mean_{b in B} min_{a in A} ||a - b||

Units are the simulator's (metres; squared metres for CD2). Nearest neighbours come from
scipy's cKDTree in float64: exact, and ~24 ms for 10k vs 10k points where torch.cdist takes
over a second and errs by up to 1e-4 in float32.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

# What chamfer_both | image_mse report per state: the keys of every results table.
SHAPE_METRICS = ("chamfer_sq", "chamfer_l2", "image_mse")


def _as_cloud(points, name: str) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
        raise ValueError(f"{name}: expected a non-empty (N, 3) point cloud, got shape {pts.shape}")
    if not np.isfinite(pts).all():
        raise ValueError(f"{name}: point cloud holds NaN or inf (the simulation may have diverged)")
    return pts


def directional_nn_distances(a, b) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-neighbour L2 distances from each point of a to b, and from each point of b to a."""
    a, b = _as_cloud(a, "a"), _as_cloud(b, "b")
    d_ab, _ = cKDTree(b).query(a, k=1)
    d_ba, _ = cKDTree(a).query(b, k=1)
    return d_ab, d_ba


def chamfer_both(a, b) -> dict[str, float]:
    """Both forms from one pair of KD-tree queries: {"chamfer_sq": CD2, "chamfer_l2": CD1}."""
    d_ab, d_ba = directional_nn_distances(a, b)
    return {
        "chamfer_sq": float(np.mean(d_ab**2) + np.mean(d_ba**2)),
        "chamfer_l2": float(np.mean(d_ab) + np.mean(d_ba)),
    }


def image_mse(a, b) -> float:
    """Mean squared error over all pixels and channels, with uint8 images scaled to [0, 1]."""
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        raise ValueError(f"image_mse: image shapes differ: {a.shape} vs {b.shape}")
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"image_mse: expected HxWx3 images, got shape {a.shape}")

    def unit(img: np.ndarray) -> np.ndarray:
        if img.dtype == np.uint8:
            return img.astype(np.float64) / 255.0
        img = img.astype(np.float64)
        if img.min() < 0 or img.max() > 1:
            raise ValueError("image_mse: float images must lie in [0, 1]")
        return img

    return float(np.mean((unit(a) - unit(b)) ** 2))
