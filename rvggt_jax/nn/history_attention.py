"""Attention of a global block over the selected history frames plus the frame itself.

This is the one place where the history of a stream meets the network: a global block
hands its projections and a `History` (the cached K/V buffers and which slots to read)
to `attend_history`, which returns the attended values. Backends that compute the same
thing differently (blocked, fused kernels) plug in here and nowhere else.
"""

import functools
from typing import Literal

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import DTypeLike

from rvggt_jax.attention_backends import BACKEND_TABLE, BY_NAME
from rvggt_jax.config import BACKENDS, Backend
from rvggt_jax.kernels import cpu_flash, pallas_attention
from rvggt_jax.kv_layout import KVLayout, dequantise
from rvggt_jax.nn import layers
from rvggt_jax.nn.block import AttentionInputs
from rvggt_jax.shapes import Array, Bool, Float, Int, Shaped

# Keys per step of the blocked loop: enough work per iteration that the loop's overhead
# vanishes, small enough that a block's logits [H, P, G * P] stay in cache. Measured on
# the 2-core CPU (BENCHMARKS.md): 271-token frames fastest at 3 frames a block, 1041-token
# frames at 1.
BLOCK_KEYS = 1024


def frames_per_block(tokens_per_frame: int) -> int:
    """History frames per step of the blocked loop (at least 1)."""
    return max(1, BLOCK_KEYS // tokens_per_frame)


def resolve_backend(name: str, platform: str | None = None, dtype: DTypeLike = jnp.float32) -> Backend:
    """`name` checked for `platform` (default: JAX's default backend): an explicit name is
    returned as it is or refused in one line, never replaced, so nothing falls back
    silently. "auto" depends on the shapes and is measured: `attention_choice.choose`.
    """
    platform = platform or jax.default_backend()
    if name == "auto":
        raise ValueError("attention 'auto' is resolved by measurement: rvggt_jax.attention_choice.choose")
    if name not in BACKENDS:
        raise ValueError(f"attention must be auto or one of {BACKENDS}, got {name!r}")
    info = BY_NAME[name]
    if info.platforms is not None and platform not in info.platforms:
        raise ValueError(info.refusal.format(platform=platform))
    if info.dtypes is not None and jnp.dtype(dtype).name not in info.dtypes:
        raise ValueError(f"attention {name!r} runs in {' or '.join(info.dtypes)} only (use --dtype {info.dtypes[0]})")
    if name == "cpu-flash":
        why_not = cpu_flash.available()
        if why_not:
            raise ValueError(why_not)
    return name


@flax.struct.dataclass
class History:
    """The cached frames one streamed frame attends to.

    Attributes:
      k: [L, H, Dh, C, P] cached keys of every slot and global layer (final form:
        k-norm and RoPE applied), in `kv_layout`'s layout.
      v: [L, H, C, P, Dh] cached values.
      slots: int32 [N] the slots to attend, chosen once per frame (ascending frame order).
      valid: bool [N] False for padding entries of `slots`, which contribute nothing.
      k_scale, v_scale: float32 [L, H, C, P] an int8 cache's scales (`kv_layout`), else None.
    """

    k: Shaped[Array, "layers heads head_dim slots tokens"]
    v: Shaped[Array, "layers heads slots tokens head_dim"]
    slots: Int[Array, " selected"]
    valid: Bool[Array, " selected"]
    k_scale: Float[Array, "layers heads slots tokens"] | None = None
    v_scale: Float[Array, "layers heads slots tokens"] | None = None


def gather_layer(history: History, layer: int | jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The selected slots' K/V of one global layer: keys [H, Dh, N * P], values
    [H, N * P, Dh] and the key mask [N * P].

    One gather per buffer straight from the flattened rows, so only the N selected
    frames of this layer are read (slicing the layer first would copy all C slots).
    """
    k_hist, v_hist = _gather(history, layer, history.slots)
    return k_hist, v_hist, jnp.repeat(history.valid, KVLayout.of(history.k).tokens)


def _gather(history: History, layer, slots: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The keys [H, Dh, n * P] and values [H, n * P, Dh] of `slots` [n] of one layer, in
    the cache's float dtype; an int8 cache's are dequantised here, the n frames only."""
    layout = KVLayout.of(history.k)
    H, Dh, P, n = layout.heads, layout.head_dim, layout.tokens, slots.shape[0]
    k = _take_rows(layout.flat_k(history.k), layout.k_rows(layer, slots)).reshape(H, Dh, n * P)
    v = _take_rows(layout.flat_v(history.v), layout.v_rows(layer, slots)).reshape(H, n * P, Dh)
    if history.k_scale is None:
        return k, v
    rows = layout.v_rows(layer, slots)  # a scale row per (layer, head, slot), as a value row
    k_scale = jnp.take(layout.flat_scale(history.k_scale), rows, axis=0, mode="clip").reshape(H, n * P)
    v_scale = jnp.take(layout.flat_scale(history.v_scale), rows, axis=0, mode="clip").reshape(H, n * P)
    return dequantise(k, k_scale, axis=1), dequantise(v, v_scale, axis=2)


def _take_rows(flat: jax.Array, rows: jax.Array) -> jax.Array:
    """flat[rows] (rows clipped into range), moved as raw bits (`layers.as_bits`)."""
    return layers.from_bits(jnp.take(layers.as_bits(flat), rows, axis=0, mode="clip"), flat.dtype)


def attend_history(
    qkv: AttentionInputs,
    history: History,
    layer: int | jax.Array,
    dtype: DTypeLike = jnp.float32,
    backend: Backend = "xla",
) -> jax.Array:
    """[P, H, Dh] float32: softmax attention of the frame's queries over its own keys and
    the selected history of global layer `layer` (int32 []), normalised jointly.

    Backends (same result up to float summation order):
      "xla": the reference form; the history's logits [H, P, N * P] are materialised.
      "blocked": online softmax (running max and sum) over blocks of history frames, a
        loop whose trip count covers only the valid selected frames: padded entries and
        empty slots cost nothing, and no buffer grows with N.
      "cpu-flash": the same online softmax as one C++ custom call (`cpu_flash.cc`) that
        reads the selected slots straight from the cache and keeps the logits in the
        core's cache; CPUs. It computes in float32 whatever `dtype` is.
      "cudnn": `jax.nn.dot_product_attention` on cuDNN's fused kernel, the valid frames
        compacted to the front and the rest cut off by `key_value_seq_lengths` (no mask
        tensor); bfloat16 on NVIDIA GPUs.
      "dpa": the same call as "cudnn" with `implementation="xla"`: runs anywhere, any
        dtype; it checks the compaction and lengths where cuDNN is absent.
      "pallas": our flash kernel (`pallas_attention.flash_gpu`, Pallas on Triton) over
        the same compacted keys, a loop over only the real key blocks; NVIDIA GPUs.
      "splash": JAX's splash-attention kernel with segment ids for the padded keys; TPUs.
      "pallas-interpret", "splash-interpret": those two kernels in Pallas interpret
        mode, on any platform (slow: for checks where the chip is absent).
    """
    if backend not in NATIVE_GRADIENT:
        # Forward-only kernels (a data-dependent loop, a custom call): differentiated by
        # the reference form's VJP (`_with_reference_gradient`), never silently wrong.
        return _with_reference_gradient(qkv, history, layer, dtype, backend)
    return _attend_history(qkv, history, layer, dtype, backend)


# Backends whose own computation JAX differentiates; the others get the reference VJP.
NATIVE_GRADIENT = tuple(b.name for b in BACKEND_TABLE if b.gradient == "native")


def _attend_history(qkv, history, layer, dtype, backend):
    """`attend_history`'s forward computation, backend by backend."""
    if backend == "xla":
        return layers.attention(qkv.q, qkv.k, qkv.v, None, dtype, extra=[gather_layer(history, layer)])
    if backend == "blocked":
        return _blocked(qkv, history, layer, dtype)
    if backend == "cpu-flash":
        count = jnp.sum(history.valid.astype(jnp.int32))
        cache = cpu_flash.Cache(history.k, history.v, history.k_scale, history.v_scale)
        return cpu_flash.history_attention(qkv.q, qkv.k, qkv.v, cache, history.slots, count, layer)
    if backend == "cudnn":
        return fused(qkv, history, layer, dtype, implementation="cudnn")
    if backend == "dpa":
        return fused(qkv, history, layer, dtype, implementation="xla")
    if backend in ("pallas", "splash", "pallas-interpret", "splash-interpret"):
        kernel = pallas_attention.flash_gpu if backend.startswith("pallas") else pallas_attention.splash_tpu
        return _kernel(qkv, history, layer, dtype, kernel, interpret=backend.endswith("-interpret"))
    raise ValueError(f"unknown attention backend {backend!r}")


def attend_frame(qkv: AttentionInputs, dtype: DTypeLike = jnp.float32, backend: Backend = "xla") -> jax.Array:
    """[P, H, Dh] float32: a frame block's attention of the tokens over their own keys.

    "cpu-flash" runs it as its kernel with no history (at 392x518 XLA's form writes and
    reads [H, P, P] logits for each of the frame blocks); every other backend keeps the
    reference form `layers.attention`, as the GPU and TPU backends only replace the
    history attention.
    """
    if backend == "cpu-flash":
        return _self_attention_flash(qkv.q, qkv.k, qkv.v)
    return layers.attention(qkv.q, qkv.k, qkv.v, None, dtype)


def _reference_vjp(reference, primals, cotangent):
    """Cotangents of `reference` (the "xla" form of the same attention) at `primals`;
    integer operands (slots, masks, the layer index) get float0 zeros."""
    floats = [jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating) for x in primals]

    def of_floats(*xs):
        it = iter(xs)
        return reference(*[next(it) if f else x for x, f in zip(primals, floats)])

    _, vjp = jax.vjp(of_floats, *[x for x, f in zip(primals, floats) if f])
    grads = iter(vjp(cotangent))
    return tuple(next(grads) if f else np.zeros(jnp.shape(x), jax.dtypes.float0) for x, f in zip(primals, floats))


@jax.custom_vjp
def _self_attention_flash(q, k, v):
    return cpu_flash.self_attention(q, k, v)


def _self_flash_fwd(q, k, v):
    return cpu_flash.self_attention(q, k, v), (q, k, v)


def _self_flash_bwd(res, g):
    q, k, v = res
    return _reference_vjp(lambda q, k, v: layers.attention(q, k, v, None, jnp.float32), (q, k, v), g)


_self_attention_flash.defvjp(_self_flash_fwd, _self_flash_bwd)


def _with_reference_gradient(qkv, history, layer, dtype, backend):
    """`_attend_history(backend)` forward, the "xla" form's VJP backward (the same
    function up to float summation order). An int8 cache has no gradient: refused."""
    if history.k_scale is not None:
        return _no_gradient_int8(qkv, history, layer, dtype, backend)
    layer = jnp.asarray(layer, jnp.int32)
    operands = (qkv.q, qkv.k, qkv.v, history.k, history.v, history.slots, history.valid, layer)
    return _attend_reference_vjp(backend, jnp.dtype(dtype).name, operands)


def _split_attend(backend, dtype_name, operands):
    """`_attend_history` of the flat operands (q, k, v, the cache's k and v, slots,
    valid, layer): the form `_attend_reference_vjp` differentiates."""
    q, k, v, hk, hv, slots, valid, layer = operands
    qkv = AttentionInputs(q=q, k=k, v=v, q_normed=q, k_raw=k)
    return _attend_history(qkv, History(k=hk, v=hv, slots=slots, valid=valid), layer, jnp.dtype(dtype_name), backend)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def _attend_reference_vjp(backend, dtype_name, operands):
    return _split_attend(backend, dtype_name, operands)


def _attend_fwd(backend, dtype_name, operands):
    return _split_attend(backend, dtype_name, operands), operands


def _attend_bwd(backend, dtype_name, operands, g):
    return (_reference_vjp(lambda *xs: _split_attend("xla", dtype_name, xs), operands, g),)


_attend_reference_vjp.defvjp(_attend_fwd, _attend_bwd)


def _no_gradient_int8(qkv, history, layer, dtype, backend):
    @jax.custom_jvp
    def forward(q):
        return _attend_history(qkv.replace(q=q), history, layer, dtype, backend)

    @forward.defjvp
    def _refuse(primals, tangents):
        raise ValueError(
            "an int8 K/V cache has no gradient (rounding); differentiate with cache_dtype float32 or bfloat16"
        )

    return forward(qkv.q)


def _online_update(carry, logits, values, dtype):
    """One block of the running softmax. carry: (max [H, P, 1], sum [H, P, 1],
    weighted values [H, P, Dh]); logits [H, P, K] (scaled, -inf where masked); values [H, K, Dh]."""
    top, total, acc = carry
    new_top = jnp.maximum(top, jnp.max(logits, axis=-1, keepdims=True))
    fix = jnp.exp(top - new_top)
    w = jnp.exp(logits - new_top)
    total = total * fix + jnp.sum(w, axis=-1, keepdims=True)
    prec = layers.matmul_precision(dtype)
    acc = acc * fix + jnp.einsum(
        "hqk,hkd->hqd", w.astype(dtype), values.astype(dtype), precision=prec, preferred_element_type=jnp.float32
    )
    return new_top, total, acc


def _blocked(qkv: AttentionInputs, history: History, layer, dtype, block: int | None = None) -> jax.Array:
    """The "blocked" backend; `block` frames per loop step (default `frames_per_block`)."""
    layout = KVLayout.of(history.k)
    Dh, P = layout.head_dim, layout.tokens
    prec = layers.matmul_precision(dtype)
    f32 = jnp.float32
    qh = jnp.swapaxes(qkv.q, 0, 1).astype(dtype)  # [H, P, Dh]
    scale = np.float32(1.0 / np.sqrt(Dh))
    # The frame's own keys open the running softmax (they are always valid, so the
    # running max is finite before any masked key is seen).
    logits = jnp.einsum("hqd,khd->hqk", qh, qkv.k.astype(dtype), precision=prec, preferred_element_type=f32) * scale
    top = jnp.max(logits, axis=-1, keepdims=True)  # [H, P, 1]
    carry = _online_update(
        (top, jnp.zeros_like(top), jnp.zeros(qh.shape, f32)), logits, jnp.swapaxes(qkv.v, 0, 1), dtype
    )
    # `select_history` puts the valid entries first (ascending frame order), so the
    # valid ones are exactly slots[:count]; blocks of g frames cover them, the last
    # block's entries past the count are masked.
    count = jnp.sum(history.valid.astype(jnp.int32))
    g = min(block or frames_per_block(P), history.slots.shape[0])
    slots = jnp.concatenate([history.slots, jnp.zeros((g,), history.slots.dtype)])

    def block(i, carry):  # one block's keys [H, Dh, g * P] and values [H, g * P, Dh]
        k, v = _gather(history, layer, jax.lax.dynamic_slice(slots, (i * g,), (g,)))
        lg = jnp.einsum("hqd,hdk->hqk", qh, k.astype(dtype), precision=prec, preferred_element_type=f32) * scale
        real = jnp.repeat(i * g + jnp.arange(g) < count, P)  # [g * P]
        return _online_update(carry, jnp.where(real[None, None, :], lg, -jnp.inf), v, dtype)

    top, total, acc = jax.lax.fori_loop(0, (count + g - 1) // g, block, carry)
    return jnp.swapaxes(acc / total, 0, 1)  # [P, H, Dh]


def fused(
    qkv: AttentionInputs, history: History, layer, dtype, implementation: Literal["cudnn", "xla"] = "cudnn"
) -> jax.Array:
    """The attention as one `jax.nn.dot_product_attention` call ([P, H, Dh] float32).

    Keys are [own P, then the N selected frames' P each]; as the valid frames come first,
    `key_value_seq_lengths` = P * (1 + valid frames) cuts off the padding with no mask.
    `implementation="xla"` is the "dpa" backend (the same call without cuDNN).
    """
    k_hist, v_hist, _ = gather_layer(history, layer)  # [H, Dh, N*P], [H, N*P, Dh]
    P = qkv.q.shape[0]
    keys = jnp.concatenate([qkv.k.astype(dtype), jnp.transpose(k_hist, (2, 0, 1)).astype(dtype)])  # [P + N*P, H, Dh]
    values = jnp.concatenate([qkv.v.astype(dtype), jnp.swapaxes(v_hist, 0, 1).astype(dtype)])
    length = P * (1 + jnp.sum(history.valid.astype(jnp.int32)))
    out = jax.nn.dot_product_attention(
        qkv.q.astype(dtype)[None],
        keys[None],
        values[None],
        key_value_seq_lengths=length[None],
        implementation=implementation,
    )
    return out[0].astype(jnp.float32)


def _kernel(qkv: AttentionInputs, history: History, layer, dtype, kernel, interpret: bool) -> jax.Array:
    """A Pallas kernel of `pallas_attention` ([P, H, Dh] float32) over the keys
    [own P, then the N selected frames' P each] of which, the valid frames coming first,
    the first P * (1 + valid frames) are real (as in `fused`)."""
    k_hist, v_hist, _ = gather_layer(history, layer)  # [H, Dh, N*P], [H, N*P, Dh]
    P, H, Dh = qkv.q.shape
    q = (jnp.swapaxes(qkv.q, 0, 1) * np.float32(1.0 / np.sqrt(Dh))).astype(dtype)  # [H, P, Dh]
    # Each part cast before the join: the same values as joining in float32 and casting.
    keys = jnp.concatenate([jnp.swapaxes(qkv.k, 0, 1).astype(dtype), jnp.swapaxes(k_hist, 1, 2).astype(dtype)], axis=1)
    values = jnp.concatenate([jnp.swapaxes(qkv.v, 0, 1).astype(dtype), v_hist.astype(dtype)], axis=1)
    length = P * (1 + jnp.sum(history.valid.astype(jnp.int32)))
    return jnp.swapaxes(kernel(q, keys, values, length, interpret=interpret), 0, 1)  # [P, H, Dh]
