"""Gradients through the stream: the training form (a causal clip) and the streaming form
(`lax.scan` over `step`) agree in outputs and gradients, the gradients match float64
finite differences, and every attention backend differentiates or refuses."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rvggt_jax.config import StreamOptions
from rvggt_jax.kernels import cpu_flash
from rvggt_jax.nn import history_attention
from rvggt_jax.nn.block import AttentionInputs
from rvggt_jax.nn.history_attention import History
from rvggt_jax.params import init_params
from rvggt_jax.parity import GRADIENTS_AGREE, REORDERED
from rvggt_jax.presets import PRESETS
from rvggt_jax.retrieval import RetrievalConfig
from rvggt_jax.state import init_state
from rvggt_jax.stream import PREDICTIONS, resolve_options
from rvggt_jax.stream import step as stream_step
from rvggt_jax.testing import float64_network
from rvggt_jax.training.clip import ClipOptions, forward_clip

CFG, HW = PRESETS["small"]
S = 3


def _frames(dtype=jnp.float32):
    return jax.random.uniform(jax.random.key(1), (S, *HW, 3), dtype=dtype)


def _stream_options(backend="xla", cache_dtype="float32"):
    """Policy full (every earlier frame attended), resolved outside any trace."""
    options = StreamOptions(retrieval=RetrievalConfig(policy="full"), attention=backend, cache_dtype=cache_dtype)
    return resolve_options(options, CFG, HW, S)


def _streamed(params, frames, options):
    """The streaming form: `step` scanned over the frames, room for the clip."""
    state = init_state(CFG, HW, S, options.kv_dtype)
    _, out = jax.lax.scan(lambda s, im: stream_step(params, s, im, cfg=CFG, options=options), state, frames)
    return out


def _objective(out):
    """A scalar that every prediction enters with its own weight."""
    return sum(jnp.mean(jnp.tanh(getattr(out, name)) * (i + 1)) for i, name in enumerate(PREDICTIONS))


def _relative(a, b):
    """max |a - b| over every leaf, relative to max |b| (in NumPy: eager jnp ops on each
    leaf's shape would compile a program apiece)."""
    a, b = ([np.asarray(x, np.float64) for x in jax.tree.leaves(t)] for t in (a, b))
    assert len(a) == len(b) and all(np.isfinite(x).all() for x in a + b)  # a NaN would slip past max
    return max(float(np.max(np.abs(x - y))) for x, y in zip(a, b)) / max(float(np.max(np.abs(y))) for y in b)


@pytest.fixture(scope="module")
def params():
    return init_params(CFG, jax.random.key(0))


def _outputs_and_gradient(forward):
    """(outputs, gradient of `_objective`) of forward(params) in one compiled call."""

    def objective(p):
        out = forward(p)
        return _objective(out), out

    return jax.jit(lambda p: jax.grad(objective, has_aux=True)(p)[::-1])


@pytest.fixture(scope="module")
def clip_form(params):
    """The clip form's (outputs, gradient): the reference the other forms meet."""
    return _outputs_and_gradient(lambda p: forward_clip(p, _frames(), cfg=CFG))(params)


@pytest.fixture(scope="module")
def clip_gradient(clip_form):
    return clip_form[1]


@pytest.mark.slow
def test_clip_form_equals_the_stream(params, clip_form):
    """Outputs to 1e-5 relative, gradients (of every parameter) to 1e-4."""
    clip, clip_gradient = clip_form
    options = _stream_options()
    streamed, stream_gradient = _outputs_and_gradient(lambda p: _streamed(p, _frames(), options))(params)
    for name in PREDICTIONS:
        assert _relative(getattr(clip, name), getattr(streamed, name)) < REORDERED, name
    assert _relative(clip_gradient, stream_gradient) < GRADIENTS_AGREE
    moving = [bool(np.any(np.asarray(g) != 0)) for g in jax.tree.leaves(stream_gradient)]
    assert sum(moving) > 0.9 * len(moving)  # the gradient reaches (nearly) every parameter


BACKENDS = ["blocked", "dpa", "cpu-flash"]


def _attention_case(seed=0):
    """A frame's q, k, v [P, H, Dh] and a 2-layer cache of 6 slots with 5 selected (3
    valid, the padded ones pointing at live slots, whose keys must get no gradient)."""
    L, H, Dh, C, P, N = 2, 2, 8, 6, 7, 5
    keys = iter(jax.random.split(jax.random.key(seed), 5))
    normal = lambda *shape: jax.random.normal(next(keys), shape, jnp.float32)  # noqa: E731
    q, k, v = normal(P, H, Dh), normal(P, H, Dh), normal(P, H, Dh)
    hk, hv = normal(L, H, Dh, C, P) * 2, normal(L, H, C, P, Dh)
    slots, valid = jnp.asarray([4, 0, 2, 5, 1], jnp.int32), jnp.arange(N) < 3
    return (q, k, v, hk, hv), slots, valid


@pytest.mark.parametrize("backend", BACKENDS)
def test_every_backend_differentiates_like_the_reference(backend):
    """The history attention's gradient with respect to the queries, the frame's keys and
    values and the whole cache, per backend (its own, or for a forward-only kernel the
    reference form's VJP), equals the "xla" form's; the frame attention likewise."""
    if backend == "cpu-flash" and cpu_flash.available():
        pytest.skip(cpu_flash.available())
    if backend == "cpu-flash":
        cpu_flash.prepare()  # the kernel is built outside any trace
    arrays, slots, valid = _attention_case()
    weights = jax.random.normal(jax.random.key(9), (7, 2, 8))

    def history_loss(backend, q, k, v, hk, hv):
        qkv = AttentionInputs(q=q, k=k, v=v, q_normed=q, k_raw=k)
        out = history_attention.attend_history(qkv, History(k=hk, v=hv, slots=slots, valid=valid), 1, backend=backend)
        return jnp.sum(jnp.tanh(out) * weights)

    def frame_loss(backend, q, k, v, *_):
        return jnp.sum(
            jnp.tanh(history_attention.attend_frame(AttentionInputs(q, k, v, q, k), backend=backend)) * weights
        )

    def gradient(loss, b):
        return jax.jit(jax.grad(functools.partial(loss, b), argnums=(0, 1, 2, 3, 4)))(*arrays)

    for loss in (history_loss, frame_loss):
        assert _relative(gradient(loss, backend), gradient(loss, "xla")) < REORDERED, loss.__name__
    # Cache slots no valid entry selects (3, and the padded entries' 5 and 1) get exactly
    # no gradient; the selected ones (4, 0, 2) of the layer read (1) do.
    hk_grad = gradient(history_loss, backend)[3]
    assert float(jnp.max(jnp.abs(hk_grad[:, :, :, jnp.asarray([1, 3, 5])]))) == 0.0
    assert float(jnp.min(jnp.max(jnp.abs(hk_grad[1][:, :, jnp.asarray([0, 2, 4])]), axis=(0, 1, 3)))) > 0.0
    assert float(jnp.max(jnp.abs(hk_grad[0]))) == 0.0


@pytest.mark.slow
def test_camera_iterations_refine_a_detached_estimate(params):
    """Training detaches the estimate each camera-head iteration refines (official
    `pred_pose_enc.detach()`): the poses are the same bits, the gradient of the last
    iteration's pose to the head's parameters is not the true one (which
    `detach=False`, checked against finite differences below, gives)."""
    from rvggt_jax.nn.camera_head import camera_head_iterations

    p = params["camera_head"]
    token = jax.random.normal(jax.random.key(3), (2 * CFG.embed_dim,))
    k = jnp.zeros((CFG.cam_trunk_depth, CFG.cam_heads, CFG.cam_head_dim, 4))
    v = jnp.zeros((CFG.cam_trunk_depth, CFG.cam_heads, 4, CFG.cam_head_dim))
    mask = jnp.zeros(4, bool)

    @functools.partial(jax.jit, static_argnums=1)
    def poses_of(head, detach):
        return camera_head_iterations(head, CFG, token, k, v, mask, detach)[0]

    assert bool(jnp.all(poses_of(p, True) == poses_of(p, False)))
    true, detached = (jax.jit(jax.grad(lambda h, d=d: jnp.sum(poses_of(h, d)[-1])))(p) for d in (False, True))
    # The last pose is the detached estimate plus the last delta, whose bias enters once:
    # exactly 1 for T and the quaternion. Undetached, every iteration's delta adds its
    # bias (4) and the estimates' embeddings add more.
    np.testing.assert_array_equal(detached["pose_branch"]["fc2"]["bias"][:7], 1.0)
    assert float(jnp.min(jnp.abs(true["pose_branch"]["fc2"]["bias"][:7] - 1.0))) > 0.5


@pytest.mark.slow
def test_bfloat16_cache_differentiates_through_its_bit_moves(params):
    """A bfloat16 cache moves its rows as uint16 bits on the CPU (`layers.as_bits`): the
    stream's gradient through it is the clip form's with the same bfloat16 K/V."""
    options = _stream_options("xla", "bfloat16")
    streamed = jax.jit(jax.grad(lambda p: _objective(_streamed(p, _frames(), options))))(params)
    clip_options = ClipOptions(kv_dtype="bfloat16")
    clip = jax.jit(jax.grad(lambda p: _objective(forward_clip(p, _frames(), cfg=CFG, options=clip_options))))(params)
    assert _relative(streamed, clip) < GRADIENTS_AGREE


@pytest.mark.slow
def test_int8_cache_refuses_to_differentiate(params):
    """Rounding has no gradient: an int8 cache under jax.grad is one clear error."""
    with pytest.raises(ValueError, match="int8 K/V cache has no gradient"):
        options = _stream_options("blocked", "int8")
        jax.grad(lambda p: _objective(_streamed(p, _frames(), options)))(params)
    with pytest.raises(ValueError, match="int8 K/V cache has no gradient"):
        options = _stream_options("xla", "int8")
        jax.grad(lambda p: _objective(_streamed(p, _frames(), options)))(params)


@pytest.mark.slow
def test_gradient_matches_float64_finite_differences():
    """The network's gradient (every prediction entering a smooth objective), computed in
    float64, against central differences along random directions that move every
    parameter. (The losses' own kinks, |r| at zero, are tested apart: tests/test_losses.py.)"""
    with jax.enable_x64(True), float64_network():
        # Parameters, directions and steps stay NumPy arrays (no compile per leaf shape).
        params = jax.tree.map(lambda a: np.asarray(a, np.float64), init_params(CFG, jax.random.key(0)))
        frames = _frames(jnp.float64)
        options = ClipOptions(dtype="float64", kv_dtype="float64")
        objective = lambda p: _objective(forward_clip(p, frames, cfg=CFG, options=options))  # noqa: E731
        value_and_grad = jax.jit(jax.value_and_grad(objective))  # one compile serves both
        value, grad = value_and_grad(params)
        assert value.dtype == jnp.float64
        loss = lambda p: value_and_grad(p)[0]  # noqa: E731

        for seed in range(2):
            rng = np.random.default_rng(seed + 10)
            v = jax.tree.map(lambda a, r=rng: r.standard_normal(a.shape), params)
            analytic = float(sum(np.vdot(g, d) for g, d in zip(jax.tree.leaves(grad), jax.tree.leaves(v))))
            eps = 1e-7  # ReLU kinks (DPT heads) spoil wider steps: 1e-5 is off by 0.6 %, 1e-7 by 1e-9
            plus = loss(jax.tree.map(lambda a, d, e=eps: a + e * d, params, v))
            minus = loss(jax.tree.map(lambda a, d, e=eps: a - e * d, params, v))
            numeric = float((plus - minus) / (2 * eps))
            assert abs(numeric - analytic) <= 1e-6 * abs(analytic), (numeric, analytic)
