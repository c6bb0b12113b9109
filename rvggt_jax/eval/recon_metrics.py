"""3D reconstruction metrics of the official evaluation (`eval/mv_recon/launch_retrieve.py`).

Per sequence: bring GT into the first camera, subtract the median depth from both
clouds, scale the prediction by median radii (`Regr3D_t_ScaleShiftInv(L21,
norm_mode=False, gt_scale=True)`), keep the central 224x224 window, rigid point-to-
point ICP (threshold 0.1, from the identity, Open3D's loop and stopping rule), PCA
normals from 30 nearest neighbours, then Accuracy / Completion / normal consistency
with exact nearest neighbours.
"""

import numpy as np
from scipy.spatial import cKDTree

CROP_HALF = 112
ICP_THRESHOLD = 0.1
ICP_MAX_ITER = 30
ICP_REL_FITNESS = 1e-6
ICP_REL_RMSE = 1e-6
NORMAL_KNN = 30
# Nearest-neighbour queries on every core (each point's answer is its own: the same values on
# any count; Open3D, which the official evaluation uses, searches on every core too).
KNN_WORKERS = -1


def lower_nanmedian(x: np.ndarray, axis: int | None = None) -> np.ndarray:
    """torch.nanmedian: the lower middle element of the non-NaN values."""
    x = np.asarray(x)
    if axis is None:
        v = np.sort(x[~np.isnan(x)])
        return v[(len(v) - 1) // 2] if len(v) else np.nan
    return np.apply_along_axis(lower_nanmedian, axis, x)


def align_to_first_camera(
    gt_world: np.ndarray, c2w_first: np.ndarray, pred: np.ndarray, valid: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The official shift + scale alignment (float32, as torch computes it).

    Args:
      gt_world: [T, H, W, 3] GT points in world coordinates.
      c2w_first: [4, 4] camera-to-world pose of frame 0.
      pred: [T, H, W, 3] predicted points (first-camera frame).
      valid: [T, H, W] bool GT validity.
    Returns:
      (gt [T, H, W, 3], pred [T, H, W, 3]) in the first camera, z-shifted, pred scaled.
    """
    f32 = np.float32
    w2c = np.linalg.inv(c2w_first.astype(f32)).astype(f32)
    gt = (gt_world.astype(f32) @ w2c[:3, :3].T + w2c[:3, 3]).astype(f32)
    pred = pred.astype(f32).copy()
    gt_z = lower_nanmedian(np.where(valid, gt[..., 2], np.nan))
    pr_z = lower_nanmedian(np.where(valid, pred[..., 2], np.nan))
    gt[..., 2] -= f32(gt_z)
    pred[..., 2] -= f32(pr_z)

    def scale(pts):
        p = np.where(valid[..., None], pts, np.nan).reshape(-1, 3)
        centre = np.array([lower_nanmedian(p[:, i]) for i in range(3)], f32)
        return lower_nanmedian(np.linalg.norm(p - centre, axis=-1).astype(f32))

    gt_scale = f32(scale(gt))
    pr_scale = f32(np.clip(scale(pred), 1e-3, 1e3))
    pred = (pred * (gt_scale / pr_scale)).astype(f32)
    return gt, pred


def central_crop(a: np.ndarray, half: int = CROP_HALF) -> np.ndarray:
    """The central 2*half x 2*half window of [T, H, W, ...] maps (cx = W // 2, cy = H // 2),
    clipped to the map for inputs smaller than the official 518x392."""
    h, w = a.shape[1:3]
    cx, cy = w // 2, h // 2
    return a[:, max(cy - half, 0) : cy + half, max(cx - half, 0) : cx + half]


def masked_clouds(gt: np.ndarray, pred: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The official point selection, per-coordinate finiteness filter included."""
    p = pred[valid > 0]
    g = gt[valid > 0]
    finite = np.isfinite(p)
    return p[finite].reshape(-1, 3).astype(np.float64), g[finite].reshape(-1, 3).astype(np.float64)


def _kabsch(src, dst):
    """Rigid 4x4 minimising |R src + t - dst| (Umeyama without scale)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    cov = (dst - mu_d).T @ (src - mu_s) / len(src)
    u, _, vt = np.linalg.svd(cov)
    s = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        s[2, 2] = -1
    rot = u @ s @ vt
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rot, mu_d - rot @ mu_s
    return m


def icp_point_to_point(
    source: np.ndarray,
    target: np.ndarray,
    threshold: float = ICP_THRESHOLD,
    init: np.ndarray | None = None,
    tree: cKDTree | None = None,
) -> np.ndarray:
    """Open3D's `registration_icp` (point-to-point, no scaling, default criteria).

    Returns (4x4 transformation, fitness, inlier_rmse).
    """
    tree = tree or cKDTree(target)
    trans = np.eye(4) if init is None else init.copy()
    pts = source @ trans[:3, :3].T + trans[:3, 3]

    def evaluate(pts):
        d, idx = tree.query(pts, k=1, distance_upper_bound=threshold, workers=KNN_WORKERS)
        ok = d < threshold
        n = ok.sum()
        fitness = n / len(pts) if len(pts) else 0.0
        rmse = np.sqrt(np.sum(d[ok] ** 2) / n) if n else 0.0
        return ok, idx, fitness, rmse

    ok, idx, fitness, rmse = evaluate(pts)
    for _ in range(ICP_MAX_ITER):
        if ok.sum() < 3:
            break
        update = _kabsch(pts[ok], target[idx[ok]])
        trans = update @ trans
        pts = pts @ update[:3, :3].T + update[:3, 3]
        prev_fitness, prev_rmse = fitness, rmse
        ok, idx, fitness, rmse = evaluate(pts)
        if abs(prev_fitness - fitness) < ICP_REL_FITNESS and abs(prev_rmse - rmse) < ICP_REL_RMSE:
            break
    return trans, fitness, rmse


def estimate_normals(points: np.ndarray, knn: int = NORMAL_KNN, tree: cKDTree | None = None) -> np.ndarray:
    """[N, 3] unit normals: smallest-eigenvalue direction of each point's 30-NN covariance."""
    tree = tree or cKDTree(points)
    k = min(knn, len(points))
    _, idx = tree.query(points, k=k, workers=KNN_WORKERS)
    nb = points[idx.reshape(len(points), k)]  # [N, k, 3]
    centred = nb - nb.mean(1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", centred, centred) / k
    _, vecs = np.linalg.eigh(cov)
    return vecs[:, :, 0]


def accuracy_completion(
    pred: np.ndarray,
    gt: np.ndarray,
    pred_normals: np.ndarray,
    gt_normals: np.ndarray,
    gt_tree: cKDTree | None = None,
    pred_tree: cKDTree | None = None,
) -> dict:
    """Accuracy (pred -> GT) and completion (GT -> pred): distances and |normal dots|."""
    gt_tree = gt_tree or cKDTree(gt)
    pred_tree = pred_tree or cKDTree(pred)
    d_acc, i_acc = gt_tree.query(pred, workers=KNN_WORKERS)
    d_comp, i_comp = pred_tree.query(gt, workers=KNN_WORKERS)
    nc1 = np.abs(np.sum(gt_normals[i_acc] * pred_normals, -1))
    nc2 = np.abs(np.sum(gt_normals * pred_normals[i_comp], -1))
    return {
        "acc": float(np.mean(d_acc)),
        "acc_med": float(np.median(d_acc)),
        "comp": float(np.mean(d_comp)),
        "comp_med": float(np.median(d_comp)),
        "nc1": float(np.mean(nc1)),
        "nc1_med": float(np.median(nc1)),
        "nc2": float(np.mean(nc2)),
        "nc2_med": float(np.median(nc2)),
    }


def reconstruction_metrics(c2w: np.ndarray, gt_world: np.ndarray, valid: np.ndarray, pred: np.ndarray) -> dict:
    """All recon metrics for one sequence.

    Args:
      c2w: [T, 4, 4] GT camera-to-world poses (only frame 0 is used).
      gt_world: [T, H, W, 3] GT world points.
      valid: [T, H, W] GT validity.
      pred: [T, H, W, 3] predicted world points (the point head, first-camera frame).
    Returns:
      dict with acc, acc_med, comp, comp_med, nc1, nc2, nc1_med, nc2_med, nc, nc_med,
      icp_transformation (4x4 list) and the point counts.
    """
    valid = np.asarray(valid).astype(bool)
    gt, pr = align_to_first_camera(np.asarray(gt_world), np.asarray(c2w)[0], np.asarray(pred), valid)
    gt, pr, v = central_crop(gt), central_crop(pr), central_crop(valid)
    p, g = masked_clouds(gt, pr, v)
    if len(p) < 3 or len(g) < 3:
        raise ValueError("fewer than 3 valid points in the central window")
    gt_tree = cKDTree(g)
    trans, fitness, rmse = icp_point_to_point(p, g, tree=gt_tree)
    p = p @ trans[:3, :3].T + trans[:3, 3]
    pred_tree = cKDTree(p)
    out = accuracy_completion(
        p, g, estimate_normals(p, tree=pred_tree), estimate_normals(g, tree=gt_tree), gt_tree, pred_tree
    )
    out["nc"] = (out["nc1"] + out["nc2"]) / 2
    out["nc_med"] = (out["nc1_med"] + out["nc2_med"]) / 2
    out.update({"icp_transformation": trans.tolist(), "icp_fitness": float(fitness), "points": int(len(p))})
    return out
