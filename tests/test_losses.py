"""The training losses on constructed cases: zero at the truth, the gradient's sign pushes
toward it, the scene normalisation forgets the world's frame and scale, and the pose
encoding round-trips through `rvggt_jax.pose`."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rvggt_jax import pose
from rvggt_jax.data import scenes
from rvggt_jax.training import losses
from rvggt_jax.training.clip import ClipOutputs

HW = (12, 16)

# The functions under test, jitted as the trainer runs them: called eagerly, each jnp op
# in them compiles a program of its own for every shape (most of this module's time).
quaternion_xyzw = jax.jit(losses.quaternion_xyzw)
pose_encoding = jax.jit(losses.pose_encoding, static_argnums=2)
normalise_clip = jax.jit(losses.normalise_clip)
camera_loss = jax.jit(losses.camera_loss, static_argnums=2)
iterations_camera_loss = jax.jit(losses.iterations_camera_loss, static_argnums=2)
regression_loss = jax.jit(losses.regression_loss)
gradient_loss = jax.jit(losses.gradient_loss)
normal_loss = jax.jit(losses.normal_loss)
clip_loss = jax.jit(losses.clip_loss, static_argnames="camera_delta")  # the weights traced: ints stay ints
quat_to_mat, extrinsics = jax.jit(pose.quat_to_mat), jax.jit(pose.extrinsics)
intrinsics = jax.jit(pose.intrinsics, static_argnums=1)


def _random_rotations(n, seed=0):
    q = np.random.default_rng(seed).normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return np.asarray(quat_to_mat(jnp.asarray(q)))


def _clip(seed=0, frames=3):
    """A small rendered clip's depth [S,H,W], c2w [S,4,4], K [S,3,3] (float64 numpy)."""
    seq = scenes.sequence(seed, frames, HW, path="orbit")
    return seq.depth.astype(np.float64), seq.c2w.astype(np.float64), seq.intrinsics.astype(np.float64)


def test_quaternion_round_trips_through_quat_to_mat():
    """Every branch of the branch-free conversion: random rotations, and half-turns about
    each axis (w = 0, where the trace branch would divide by zero)."""
    rots = np.concatenate(
        [_random_rotations(64), np.stack([np.diag(d) for d in ([1, -1, -1], [-1, 1, -1], [-1, -1, 1])])]
    )
    q = quaternion_xyzw(jnp.asarray(rots, jnp.float32))
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-6)
    assert bool(jnp.all(q[:, 3] >= 0))
    np.testing.assert_allclose(quat_to_mat(q), rots, atol=1e-5)


def test_pose_encoding_round_trips_through_extrinsics_and_intrinsics():
    rots = _random_rotations(5, seed=1)
    t = np.random.default_rng(2).normal(size=(5, 3))
    w2c = np.concatenate([rots, t[..., None]], -1).astype(np.float32)
    k = np.stack([scenes.intrinsics(HW, np.deg2rad(fov)) for fov in (40, 55, 60, 75, 90)]).astype(np.float32)
    enc = pose_encoding(jnp.asarray(w2c), jnp.asarray(k), HW)
    np.testing.assert_allclose(extrinsics(enc), w2c, atol=1e-5)
    np.testing.assert_allclose(intrinsics(enc, HW), k, rtol=1e-5)


def test_normalise_clip_forgets_the_world_frame_and_scale():
    """A rigid motion of the whole world and a rescale of it give the same targets; the
    scale comes out multiplied by the rescale; frame 0 is the identity camera."""
    depth, c2w, k = _clip()
    base = normalise_clip(jnp.asarray(depth), jnp.asarray(c2w), jnp.asarray(k))
    motion = np.eye(4)
    motion[:3, :3] = _random_rotations(1, seed=3)[0]
    motion[:3, 3] = [3.0, -1.0, 7.0]
    s = 2.5
    scaled = c2w.copy()
    scaled[:, :3, 3] *= s
    moved = normalise_clip(jnp.asarray(depth * s), jnp.asarray(motion @ scaled), jnp.asarray(k))
    for name in ("pose_enc", "depth", "world_points"):
        np.testing.assert_allclose(getattr(moved, name), getattr(base, name), atol=2e-5, err_msg=name)
    np.testing.assert_allclose(moved.scale, base.scale * s, rtol=1e-5)
    np.testing.assert_allclose(base.pose_enc[0, :7], [0, 0, 0, 0, 0, 0, 1], atol=1e-6)
    # The mean distance of the normalised points to camera 0 is 1.
    dist = np.linalg.norm(np.asarray(base.world_points), axis=-1)[np.asarray(base.valid)]
    np.testing.assert_allclose(dist.mean(), 1.0, rtol=1e-3)


def test_normalised_points_agree_with_the_normalised_cameras():
    """Frame i's points, taken back into camera i by its normalised w2c, have its depth."""
    depth, c2w, k = _clip(seed=4)
    t = normalise_clip(jnp.asarray(depth), jnp.asarray(c2w), jnp.asarray(k))
    w2c = np.asarray(extrinsics(t.pose_enc))
    cam = np.einsum("sij,shwj->shwi", w2c[:, :, :3], np.asarray(t.world_points)) + w2c[:, None, None, :, 3]
    valid = np.asarray(t.valid)
    np.testing.assert_allclose(cam[..., 2][valid], np.asarray(t.depth)[valid], rtol=1e-4, atol=1e-5)


def _truth_outputs(t: losses.ClipTargets) -> ClipOutputs:
    ones = jnp.ones(t.depth.shape)
    return ClipOutputs(
        t.pose_enc, t.depth[..., None], ones, t.world_points, ones, jnp.repeat(t.pose_enc[:, None], 4, 1)
    )


@pytest.mark.slow
def test_clip_loss_is_zero_at_the_truth_with_unit_confidence():
    depth, c2w, k = _clip(seed=5)
    t = normalise_clip(jnp.asarray(depth), jnp.asarray(c2w), jnp.asarray(k))
    terms = clip_loss(_truth_outputs(t), t)
    for name in ("total", "camera", "depth", "points"):
        assert abs(float(getattr(terms, name))) < 1e-5, (name, float(getattr(terms, name)))


def test_clip_loss_weights_each_term_by_its_weight():
    """`rvggt train --loss-weights C,D,P`: the total is C camera + D depth + P points, and
    the default is VGGT's 5, 1, 1, on outputs away from the truth (every term non-zero)."""
    depth, c2w, k = _clip(seed=5)
    t = normalise_clip(jnp.asarray(depth), jnp.asarray(c2w), jnp.asarray(k))
    truth = _truth_outputs(t)
    off = jax.tree.map(lambda a: a * 1.1 + 0.05, truth)  # confidences 1.15: still valid
    default = clip_loss(off, t)
    assert min(float(default.camera), float(default.depth), float(default.points)) > 1e-3
    assert losses.LOSS_WEIGHTS == (5.0, 1.0, 1.0)
    for weights in [(1.0, 0.0, 0.0), (0.0, 2.0, 0.0), (0.5, 0.25, 3.0), losses.LOSS_WEIGHTS]:
        terms = clip_loss(off, t, weights=weights)
        expected = sum(w * float(getattr(default, n)) for w, n in zip(weights, ("camera", "depth", "points")))
        np.testing.assert_allclose(float(terms.total), expected, rtol=1e-6)
    np.testing.assert_allclose(float(default.total), float(clip_loss(off, t, weights=(5, 1, 1)).total))


@pytest.mark.parametrize("delta", [None, 0.1])
def test_camera_loss_gradient_points_to_the_truth(delta):
    target = jnp.asarray(np.random.default_rng(6).normal(size=(4, 9)), jnp.float32)
    offset = jnp.asarray(np.random.default_rng(7).normal(size=(4, 9)), jnp.float32)
    assert float(camera_loss(target, target, delta)) == 0.0
    grad = jax.grad(camera_loss)(target + offset, target, delta)
    assert bool(jnp.all(jnp.sign(grad) == jnp.sign(offset)))
    # Rotation and translation count 1, the field of view 0.5 (VGGT's weights).
    g = np.abs(np.asarray(jax.grad(camera_loss)(target + 1.0, target, None)))
    np.testing.assert_allclose(g[:, :3], 1 / 12)
    np.testing.assert_allclose(g[:, 7:], 0.5 / 8)


def test_every_refinement_iteration_is_supervised_the_last_most():
    """Iteration k of 4 counts gamma^(3-k) / 4 (VGGT's compute_camera_loss, gamma 0.6):
    iterations off by c_k in every translation component give sum(gamma^(3-k) c_k) / 4."""
    target = jnp.asarray(np.random.default_rng(8).normal(size=(5, 9)), jnp.float32)
    offsets = np.array([0.4, 0.3, 0.2, 0.1], np.float32)
    shift = np.zeros((4, 9), np.float32)
    shift[:, :3] = offsets[:, None]
    iterations = target[:, None] + shift  # [S, 4, 9]
    assert float(iterations_camera_loss(jnp.repeat(target[:, None], 4, 1), target)) == 0.0
    expected = sum(0.6 ** (3 - k) * offsets[k] for k in range(4)) / 4
    np.testing.assert_allclose(float(iterations_camera_loss(iterations, target)), expected, rtol=1e-6)


@pytest.mark.slow
def test_regression_loss_moves_prediction_and_confidence_the_right_way():
    """The residual's gradient points back to the target; the confidence's optimum is
    alpha / r (high where the error is small), so its gradient has the sign of c - alpha / r."""
    rng = np.random.default_rng(8)
    target = jnp.asarray(rng.normal(size=(2, 4, 5, 3)), jnp.float32)
    offset = jnp.asarray(rng.normal(size=(2, 4, 5, 3)), jnp.float32)
    mask = jnp.ones((2, 4, 5), bool)
    conf = jnp.ones((2, 4, 5))
    assert abs(float(regression_loss(target, conf, target, mask))) < 1e-6
    g_pred = jax.grad(regression_loss)(target + offset, conf, target, mask)
    assert float(jnp.sum(g_pred * offset)) > 0  # a step against the gradient shrinks the offset
    r = jnp.linalg.norm(offset, axis=-1)
    for c in (0.5 * losses.CONF_ALPHA / r, 2.0 * losses.CONF_ALPHA / r):
        g_conf = jax.grad(regression_loss, argnums=1)(target + offset, c, target, mask)
        assert bool(jnp.all(jnp.sign(g_conf) == jnp.sign(c - losses.CONF_ALPHA / r)))
    # Masked pixels do not count.
    half = mask.at[:, :2].set(False)
    g_masked = jax.grad(regression_loss)(target + offset, conf, target, half)
    assert float(jnp.max(jnp.abs(g_masked[:, :2]))) == 0.0


@pytest.mark.slow
def test_gradient_and_normal_terms_see_shape_not_offset_or_scale():
    """A constant depth offset has no gradient loss; a bumpy one has. Normals ignore a scale
    of the point map, and a rotated point map has a positive normal loss."""
    mask = jnp.ones((1, 16, 16), bool)
    flat = jnp.full((1, 16, 16, 1), 0.3)
    assert float(gradient_loss(flat, mask)) == 0.0
    bumpy = flat + 0.1 * jnp.sin(jnp.arange(16.0))[None, :, None, None]
    assert float(gradient_loss(bumpy, mask)) > 0.01
    depth, c2w, k = _clip(seed=9, frames=1)
    t = normalise_clip(jnp.asarray(depth[:, :16, :16]), jnp.asarray(c2w), jnp.asarray(k))
    p, m = t.world_points, t.valid
    assert float(normal_loss(p, p, m)) < 1e-6
    assert float(normal_loss(3.0 * p, p, m)) < 1e-5
    rot = jnp.asarray(_random_rotations(1, seed=10)[0], jnp.float32)
    assert float(normal_loss(p @ rot.T, p, m)) > 0.05
