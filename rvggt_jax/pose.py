"""Camera parameters from the 9-d pose encoding (official `utils/pose_enc.py`).

pose_enc = [t (3), quaternion x, y, z, w (scalar last) (4), fov_h, fov_w]. [R | t] is
world-to-camera in OpenCV axes (x right, y down, z forward); the world frame is the
camera frame of frame 0.
"""

import jax
import jax.numpy as jnp
import numpy as np


def quat_to_mat(q: jax.Array) -> jax.Array:
    """[..., 4] quaternion (x, y, z, w), not necessarily unit -> [..., 3, 3] rotation."""
    i, j, k, r = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    two_s = 2.0 / jnp.sum(q * q, axis=-1)
    rows = [
        1 - two_s * (j * j + k * k),
        two_s * (i * j - k * r),
        two_s * (i * k + j * r),
        two_s * (i * j + k * r),
        1 - two_s * (i * i + k * k),
        two_s * (j * k - i * r),
        two_s * (i * k - j * r),
        two_s * (j * k + i * r),
        1 - two_s * (i * i + j * j),
    ]
    return jnp.stack(rows, axis=-1).reshape(q.shape[:-1] + (3, 3))


def extrinsics(pose_enc: jax.Array) -> jax.Array:
    """[..., 9] -> [..., 3, 4] world-to-camera [R | t]."""
    rot = quat_to_mat(pose_enc[..., 3:7])
    return jnp.concatenate([rot, pose_enc[..., :3, None]], axis=-1)


def intrinsics(pose_enc: jax.Array, image_hw: tuple[int, int]) -> jax.Array:
    """[..., 9] and (H, W) -> [..., 3, 3] pinhole K with the principal point at the centre."""
    height, width = image_hw
    fy = (height / 2.0) / jnp.tan(pose_enc[..., 7] / 2.0)
    fx = (width / 2.0) / jnp.tan(pose_enc[..., 8] / 2.0)
    zero, one = jnp.zeros_like(fx), jnp.ones_like(fx)
    rows = [fx, zero, jnp.full_like(fx, width / 2.0), zero, fy, jnp.full_like(fx, height / 2.0), zero, zero, one]
    return jnp.stack(rows, axis=-1).reshape(fx.shape + (3, 3))


def camera_to_world(w2c: jax.Array) -> jax.Array:
    """[..., 3, 4] world-to-camera -> [..., 3, 4] camera-to-world [R^T | -R^T t]."""
    rot_t = jnp.swapaxes(w2c[..., :3, :3], -1, -2)
    centre = -jnp.einsum("...ij,...j->...i", rot_t, w2c[..., :3, 3])
    return jnp.concatenate([rot_t, centre[..., None]], axis=-1)


def rotation_angle_deg(r: np.ndarray) -> np.ndarray:
    """float64 [...] the angle in degrees of each rotation r [..., 3, 3] (from its trace)."""
    return np.degrees(np.arccos(np.clip((np.trace(r, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)))


def rotation_to_quaternion_wxyz(rot: np.ndarray) -> np.ndarray:
    """[3, 3] rotation -> unit quaternion (w, x, y, z), w >= 0."""
    m = np.asarray(rot, np.float64)
    t = np.trace(m)
    if t > 0:
        s = np.sqrt(t + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q) / np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def unproject_depth(depth: np.ndarray, intrinsics_k: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """World points float32 [H, W, 3] of a depth map [H, W] (z along the optical axis)
    seen by the pinhole camera K [3, 3] at camera-to-world c2w [3, 4] (OpenCV axes)."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    z = depth.astype(np.float64)
    cam = np.stack(
        [(u - intrinsics_k[0, 2]) / intrinsics_k[0, 0] * z, (v - intrinsics_k[1, 2]) / intrinsics_k[1, 1] * z, z], -1
    )
    return (cam @ np.asarray(c2w)[:3, :3].T + np.asarray(c2w)[:3, 3]).astype(np.float32)


def intrinsics_after_preprocess(
    k_input: tuple[float, float, float, float], input_hw: tuple[int, int], model_hw: tuple[int, int]
) -> np.ndarray:
    """K [3, 3] in model pixels of intrinsics (fx, fy, cx, cy) given in input pixels,
    through the official preprocessing (resize to the model width, centre crop of the
    height) and, for a frame whose own preprocessed height is not the stream's, the resize
    of its height to the stream's (`frames.FileSource` conforms mixed sizes so); pixel
    centres map as (x + 0.5) * scale - 0.5."""
    from rvggt_jax.preprocess import preprocessed_hw, resized_height

    fx, fy, cx, cy = k_input
    h, w = input_hw
    model_h, model_w = model_hw
    own_h, _ = preprocessed_hw(input_hw, model_w)
    resized_h = resized_height(input_hw, model_w)
    sx, sy = model_w / w, resized_h / h
    top = (resized_h - own_h) // 2 if resized_h > own_h else 0
    fy_m, cy_m = fy * sy, (cy + 0.5) * sy - 0.5 - top
    if own_h != model_h:  # the height resized to the stream's
        conform = model_h / own_h
        fy_m, cy_m = fy_m * conform, (cy_m + 0.5) * conform - 0.5
    return np.array([[fx * sx, 0, (cx + 0.5) * sx - 0.5], [0, fy_m, cy_m], [0, 0, 1]], np.float64)
