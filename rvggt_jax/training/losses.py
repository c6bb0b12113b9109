"""The losses a StreamVGGT-shaped model trains with, against exact ground truth.

StreamVGGT itself distils a VGGT teacher (official `src/dust3r/losses.py`, `DistillLoss`);
without a teacher the targets are ground truth, supervised as VGGT's own training does
(facebookresearch/vggt `training/loss.py`): camera, depth and point losses, each dense
one with its confidence (aleatoric) term and a gradient term, after one scale
normalisation of the ground truth per clip (`normalise_clip`). Predictions are never
normalised. Every function is pure and takes a single clip (vmap for a batch).

Shapes: S frames of H x W. Masks are bool [S, H, W] (True where the ground truth is
valid: positive, finite depth).
"""

import flax.struct
import jax
import jax.numpy as jnp

from rvggt_jax.training.clip import ClipOutputs

CAMERA_WEIGHTS = (1.0, 1.0, 0.5)  # translation, rotation, field of view (VGGT's)
CONF_ALPHA = 0.2  # weight of -log(confidence) (VGGT's regression_loss alpha)
GRADIENT_STRIDES = (1, 2, 4, 8)  # VGGT's "grad" loss: 4 scales
NORMAL_STRIDES = (1, 2, 4)  # VGGT's "normal" loss: 3 scales
TRANSLATION_CLAMP = 100.0
ITERATION_GAMMA = 0.6  # VGGT's `compute_camera_loss`: iteration k of 4 weighted gamma^(3-k)


@flax.struct.dataclass
class ClipTargets:
    """A clip's ground truth in the network's frame: frame 0's camera, one scale per clip.

    Attributes:
      pose_enc: float32 [S, 9] the pose encoding of each camera (`rvggt_jax.pose`).
      depth: float32 [S, H, W] z-depth / scale.
      world_points: float32 [S, H, W, 3] points in frame 0's camera / scale.
      valid: bool [S, H, W].
      scale: float32 [] the clip's scale (mean distance of valid points to camera 0).
    """

    pose_enc: jax.Array
    depth: jax.Array
    world_points: jax.Array
    valid: jax.Array
    scale: jax.Array


def quaternion_xyzw(rot: jax.Array) -> jax.Array:
    """[..., 3, 3] rotation -> [..., 4] unit quaternion (x, y, z, w), w >= 0 (the official
    `mat_to_quat` standardisation); branch-free, so it runs under jit and vmap."""
    m = rot
    t = jnp.stack(
        [
            1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
            1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
            1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2],
            1 + m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2],
        ],
        -1,
    )
    # Candidate quaternions, each from the largest of its own diagonal combination.
    qx = jnp.stack(
        [t[..., 0], m[..., 1, 0] + m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 2, 1] - m[..., 1, 2]], -1
    )
    qy = jnp.stack(
        [m[..., 1, 0] + m[..., 0, 1], t[..., 1], m[..., 2, 1] + m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0]], -1
    )
    qz = jnp.stack(
        [m[..., 0, 2] + m[..., 2, 0], m[..., 2, 1] + m[..., 1, 2], t[..., 2], m[..., 1, 0] - m[..., 0, 1]], -1
    )
    qw = jnp.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1], t[..., 3]], -1
    )
    candidates = jnp.stack([qx, qy, qz, qw], -2)  # [..., 4, 4]
    best = jnp.argmax(t, axis=-1)
    q = jnp.take_along_axis(candidates, best[..., None, None], axis=-2)[..., 0, :]
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    return jnp.where(q[..., 3:4] < 0, -q, q)


def pose_encoding(w2c: jax.Array, intrinsics: jax.Array, image_hw: tuple[int, int]) -> jax.Array:
    """[..., 9] encoding of world-to-camera [..., 3, 4] and K [..., 3, 3] (official
    `extri_intri_to_pose_encoding`): t, quaternion xyzw, fov_h, fov_w."""
    h, w = image_hw
    fov_h = 2 * jnp.arctan((h / 2) / intrinsics[..., 1, 1])
    fov_w = 2 * jnp.arctan((w / 2) / intrinsics[..., 0, 0])
    return jnp.concatenate([w2c[..., :3, 3], quaternion_xyzw(w2c[..., :3, :3]), fov_h[..., None], fov_w[..., None]], -1)


def normalise_clip(depth: jax.Array, c2w: jax.Array, intrinsics: jax.Array) -> ClipTargets:
    """Ground truth in the network's frame (VGGT's `normalize_camera_extrinsics_and_points_batch`).

    Args:
      depth: float [S, H, W] z-depth, <= 0 or non-finite where unknown.
      c2w: float [S, 4, 4] camera-to-world (OpenCV axes).
      intrinsics: float [S, 3, 3] pinhole K.
    Cameras become relative to frame 0 (world = camera 0), and translations, depths and
    points are divided by one scale: the mean distance of the clip's valid points to
    camera 0 (clamped to [1e-6, 1e6]).
    """
    S, H, W = depth.shape
    valid = jnp.isfinite(depth) & (depth > 0)
    z = jnp.where(valid, depth, 0.0)
    u, v = jnp.meshgrid(jnp.arange(W, dtype=float) + 0.5, jnp.arange(H, dtype=float) + 0.5)
    fx, fy = intrinsics[:, 0, 0, None, None], intrinsics[:, 1, 1, None, None]
    cx, cy = intrinsics[:, 0, 2, None, None], intrinsics[:, 1, 2, None, None]
    cam = jnp.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], -1)  # [S, H, W, 3]
    to_first = jnp.linalg.inv(c2w[0]) @ c2w  # [S, 4, 4] camera i -> camera 0
    points = jnp.einsum("sij,shwj->shwi", to_first[:, :3, :3], cam) + to_first[:, None, None, :3, 3]
    count = jnp.sum(valid)
    scale = jnp.clip(
        jnp.sum(jnp.where(valid, jnp.linalg.norm(points, axis=-1), 0.0)) / (count.astype(points.dtype) + 1e-3),
        1e-6,
        1e6,
    )
    w2c = jnp.linalg.inv(to_first)[:, :3, :]  # camera 0 -> camera i
    w2c = w2c.at[:, :, 3].divide(scale)
    return ClipTargets(
        pose_enc=pose_encoding(w2c, intrinsics, (H, W)).astype(jnp.float32),
        depth=(z / scale).astype(jnp.float32),
        world_points=jnp.where(valid[..., None], points / scale, 0.0).astype(jnp.float32),
        valid=valid,
        scale=scale.astype(jnp.float32),
    )


def huber(e: jax.Array, delta: float) -> jax.Array:
    a = jnp.abs(e)
    return jnp.where(a <= delta, 0.5 * e * e / delta, a - 0.5 * delta)


def camera_loss(pred: jax.Array, target: jax.Array, delta: float | None = None) -> jax.Array:
    """float32 []: VGGT's camera loss on the 9-d encoding (vggt `camera_loss_single`):
    mean |dT| + mean |dq| + 0.5 mean |dFoV| over frames and components, dT clamped at
    100; with `delta`, a Huber of that width (StreamVGGT's released loss, delta 0.1).
    pred, target: [S, 9]."""
    rho = jnp.abs if delta is None else (lambda e: huber(e, delta))
    dt = jnp.clip(rho(pred[:, :3] - target[:, :3]), max=TRANSLATION_CLAMP)
    wt, wq, wf = CAMERA_WEIGHTS
    return (
        wt * jnp.mean(dt)
        + wq * jnp.mean(rho(pred[:, 3:7] - target[:, 3:7]))
        + wf * jnp.mean(rho(pred[:, 7:] - target[:, 7:]))
    )


def _masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    return jnp.sum(jnp.where(mask, x, 0.0)) / jnp.maximum(jnp.sum(mask), 1).astype(x.dtype)


def gradient_loss(residual: jax.Array, mask: jax.Array, strides=GRADIENT_STRIDES) -> jax.Array:
    """float32 []: VGGT's "grad" term: at each stride, the L1 of the x and y differences
    of the residual (pred - target) [S, H, W, C] between two valid pixels, averaged over
    those pairs, then over strides."""
    total = 0.0
    for s in strides:
        r, m = residual[:, ::s, ::s], mask[:, ::s, ::s]
        dx = jnp.sum(jnp.abs(r[:, :, 1:] - r[:, :, :-1]), -1)
        dy = jnp.sum(jnp.abs(r[:, 1:] - r[:, :-1]), -1)
        total += _masked_mean(jnp.minimum(dx, 100.0), m[:, :, 1:] & m[:, :, :-1])
        total += _masked_mean(jnp.minimum(dy, 100.0), m[:, 1:] & m[:, :-1])
    return total / len(strides)


def _normals(points: jax.Array, s: int) -> jax.Array:
    """[S, H', W', 3] unit normals of a point map from forward differences at stride s."""
    p = points[:, ::s, ::s]
    dx = p[:, :-1, 1:] - p[:, :-1, :-1]
    dy = p[:, 1:, :-1] - p[:, :-1, :-1]
    n = jnp.cross(dx, dy)
    return n / jnp.sqrt(jnp.sum(n * n, -1, keepdims=True) + 1e-12)


def normal_loss(pred: jax.Array, target: jax.Array, mask: jax.Array, strides=NORMAL_STRIDES) -> jax.Array:
    """float32 []: VGGT's "normal" term: 1 - cos between the normals of the predicted and
    true point maps [S, H, W, 3], where all three points are valid, mean over strides."""
    total = 0.0
    for s in strides:
        m = mask[:, ::s, ::s]
        both = m[:, :-1, :-1] & m[:, :-1, 1:] & m[:, 1:, :-1]
        cos = jnp.sum(_normals(pred, s) * _normals(target, s), -1)
        total += _masked_mean(1.0 - cos, both)
    return total / len(strides)


def regression_loss(pred, conf, target, mask, alpha: float = CONF_ALPHA) -> jax.Array:
    """float32 []: VGGT's `regression_loss` conf and regression parts: the mean over valid
    pixels of c * r - alpha * log c, plus the plain mean r, with r = ||pred - target||_2
    over channels. pred, target: [S, H, W, C]; conf: [S, H, W] (> 0, `expp1`)."""
    r = jnp.sqrt(jnp.sum(jnp.square(pred - target), -1) + 1e-12) - 1e-6
    r = jnp.where(mask, r, 0.0)
    return _masked_mean(conf * r - alpha * jnp.log(conf), mask) + _masked_mean(r, mask)


@flax.struct.dataclass
class LossTerms:
    """float32 [] each: the weighted total and its parts (logged by the trainer)."""

    total: jax.Array
    camera: jax.Array
    depth: jax.Array
    points: jax.Array


LOSS_WEIGHTS = (5.0, 1.0, 1.0)  # camera, depth, points: the brief's recipe (VGGT config)


def iterations_camera_loss(iterations: jax.Array, target: jax.Array, delta: float | None = None) -> jax.Array:
    """float32 []: the camera loss of every refinement iteration, iteration k of n weighted
    gamma^(n-1-k), summed and divided by n (VGGT `training/loss.py`, `compute_camera_loss`):
    the last counts most, and the early ones learn a coarse pose the later ones refine.
    iterations: [S, n, 9]; target: [S, 9]."""
    n = iterations.shape[1]
    per = jax.vmap(lambda p: camera_loss(p, target, delta), in_axes=1)(iterations)  # [n]
    weights = ITERATION_GAMMA ** (n - 1 - jnp.arange(n)).astype(float)
    return jnp.sum(weights * per) / n


def clip_loss(
    outputs: ClipOutputs,
    targets: ClipTargets,
    camera_delta: float | None = None,
    weights: tuple[float, float, float] = LOSS_WEIGHTS,
) -> LossTerms:
    """The sum of the camera loss (over the head's iterations) and the depth and point
    losses (each with its confidence, regression and gradient / normal terms) for one
    clip, weighted by `weights` (camera, depth, points)."""
    mask = targets.valid
    cam = iterations_camera_loss(outputs.pose_iterations, targets.pose_enc, camera_delta)
    d_pred, d_true = outputs.depth, targets.depth[..., None]
    depth = regression_loss(d_pred, outputs.depth_conf, d_true, mask) + gradient_loss(
        jnp.where(mask[..., None], d_pred - d_true, 0.0), mask
    )
    p_pred, p_true = outputs.world_points, targets.world_points
    points = regression_loss(p_pred, outputs.world_points_conf, p_true, mask) + normal_loss(p_pred, p_true, mask)
    w_camera, w_depth, w_points = weights
    total = w_camera * cam + w_depth * depth + w_points * points
    return LossTerms(total=total, camera=cam, depth=depth, points=points)


def per_clip(fn):
    """`fn` over a leading batch axis of clips, averaged (a batch's loss)."""
    return lambda *args: jax.tree.map(jnp.mean, jax.vmap(fn)(*args))
