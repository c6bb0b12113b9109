"""Camera-pose metrics of the official evaluation (`eval/pose_evaluation`, evo).

ATE: RMSE of position errors after a Sim(3) Umeyama alignment of the estimate onto
the ground truth. RPE (delta 1 frame, all pairs): for consecutive frames, E =
(Q_i^-1 Q_j)^-1 (P_i^-1 P_j) with Q = GT and P = the aligned estimate; RMSE of |t(E)|
and of the rotation angle of E in degrees.

`reading="official"` (default) treats the predicted world-to-camera extrinsics as
camera-to-world poses, as the official evaluation does (the fixtures README's pose
metrics section); `"corrected"`
inverts them first.
"""

import numpy as np

from rvggt_jax.pose import rotation_angle_deg, rotation_to_quaternion_wxyz


def quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def tum_rows(poses_4x4: np.ndarray) -> np.ndarray:
    """[N, 4, 4] camera-to-world -> [N, 7] rows (x, y, z, qw, qx, qy, qz), as c2w_to_tumpose."""
    rows = []
    for m in np.asarray(poses_4x4, np.float64):
        q = rotation_to_quaternion_wxyz(m[:3, :3])
        rows.append(np.concatenate([m[:3, 3], q]))
    return np.asarray(rows)


def _se3(rows):
    """[N, 7] TUM rows -> [N, 4, 4] (evo re-normalises the quaternions)."""
    out = np.tile(np.eye(4), (len(rows), 1, 1))
    for i, r in enumerate(rows):
        out[i, :3, :3] = quat_wxyz_to_matrix(r[3:])
        out[i, :3, 3] = r[:3]
    return out


def umeyama_sim3(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(R, t, s) minimising |s R src + t - dst| over points [N, 3] (evo's umeyama_alignment)."""
    x, y = np.asarray(src, np.float64).T, np.asarray(dst, np.float64).T
    n = x.shape[1]
    mx, my = x.mean(1), y.mean(1)
    sigma_x = np.sum(np.linalg.norm(x - mx[:, None], axis=0) ** 2) / n
    cov = (y - my[:, None]) @ (x - mx[:, None]).T / n
    u, d, vt = np.linalg.svd(cov)
    if np.linalg.matrix_rank(cov) < 2:
        raise ValueError("degenerate covariance rank: Umeyama alignment is not possible")
    s_mat = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        s_mat[2, 2] = -1
    rot = u @ s_mat @ vt
    scale = np.trace(np.diag(d) @ s_mat) / sigma_x
    return rot, my - scale * rot @ mx, scale


def trajectory_metrics(est_rows: np.ndarray, gt_rows: np.ndarray) -> dict:
    """ATE, RPE-trans, RPE-rot (degrees) of TUM rows [N, 7] (same length, associated)."""
    est, gt = _se3(est_rows), _se3(gt_rows)
    rot, t, s = umeyama_sim3(est[:, :3, 3], gt[:, :3, 3])
    aligned = est.copy()
    aligned[:, :3, 3] *= s  # evo: scale the positions, then left-multiply the SE(3)
    left = np.eye(4)
    left[:3, :3], left[:3, 3] = rot, t
    aligned = left @ aligned
    ate = float(np.sqrt(np.mean(np.sum((aligned[:, :3, 3] - gt[:, :3, 3]) ** 2, axis=1))))
    trans, angles = [], []
    for i in range(len(gt) - 1):
        q_rel = np.linalg.inv(gt[i]) @ gt[i + 1]
        p_rel = np.linalg.inv(aligned[i]) @ aligned[i + 1]
        e = np.linalg.inv(q_rel) @ p_rel
        trans.append(np.linalg.norm(e[:3, 3]))
        angles.append(rotation_angle_deg(e[:3, :3]))
    rmse = lambda v: float(np.sqrt(np.mean(np.square(v)))) if len(v) else float("nan")  # noqa: E731
    return {"ate": ate, "rpe_trans": rmse(trans), "rpe_rot": rmse(angles), "sim3_scale": float(s)}


def pose_metrics(
    pose_enc: np.ndarray, gt_c2w: np.ndarray, image_hw: tuple[int, int] = (392, 518), reading: str = "official"
) -> dict:
    """Metrics of one sequence from the model's pose encodings.

    Args:
      pose_enc: [N, 9] predicted pose encodings.
      gt_c2w: [N, 4, 4] GT camera-to-world poses.
      image_hw: the model input size (for the intrinsics record only).
      reading: "official" (w2c used as c2w) or "corrected" (w2c inverted).
    Returns:
      dict with ate, rpe_trans, rpe_rot, pred_tum [N, 7], extrinsics, intrinsics.
    """
    import jax.numpy as jnp

    from rvggt_jax.pose import extrinsics, intrinsics

    enc = jnp.asarray(pose_enc, jnp.float32)
    w2c = np.asarray(extrinsics(enc), np.float64)
    k = np.asarray(intrinsics(enc, image_hw), np.float64)
    mats = np.tile(np.eye(4), (len(w2c), 1, 1))
    mats[:, :3, :4] = w2c
    if reading == "corrected":
        mats = np.linalg.inv(mats)
    elif reading != "official":
        raise ValueError(f"reading must be 'official' or 'corrected', got {reading!r}")
    pred_rows = tum_rows(mats)
    gt_rows = tum_rows(gt_c2w)
    out = trajectory_metrics(pred_rows, gt_rows)
    out.update({"pred_tum": pred_rows.tolist(), "extrinsics": w2c.tolist(), "intrinsics": k.tolist()})
    return out
