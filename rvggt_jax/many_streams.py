"""Many independent streams at once: a batch axis sharded over devices, and over hosts.

One process: `stream_batch(params, frames[B, ...])` splits the B streams over its
devices. Many processes (`jax.distributed`, one per host or accelerator): every process
passes its own streams, the same number B_local each; they become one global batch of
P x B_local streams (process p's streams are rows p*B_local ... (p+1)*B_local - 1) on a
mesh of every process's devices, each device holding only its own streams; no stream
ever leaves its host. `local_streams` gives a process its own rows back as NumPy.
"""

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from rvggt_jax.config import ModelConfig, StreamOptions
from rvggt_jax.params import Params
from rvggt_jax.state import StreamState, init_state
from rvggt_jax.stream import FrameOutputs, _scan_frames, check_fits, resolve_options


def _scan_batch_frames(params, states, frames, cfg, options, mesh):
    """Each device scans its own streams (a vmap over them) inside a shard_map: no
    partitioner has to reason about the step, whose custom calls (the cpu-flash kernel)
    it could only run by gathering every stream onto every device."""
    local = lambda p, s, f: jax.vmap(lambda s1, f1: _scan_frames(p, s1, f1, cfg, options))(s, f)  # noqa: E731
    batch = PartitionSpec("batch")
    return jax.shard_map(local, mesh=mesh, in_specs=(PartitionSpec(), batch, batch), out_specs=batch)(
        params, states, frames
    )


_STATIC = ("cfg", "options", "mesh")
# Takes over its input states, like `stream`'s scan: a caller's states are copied first.
_scan_batch = jax.jit(_scan_batch_frames, static_argnames=_STATIC, donate_argnames=("states",))


def batch_mesh(local_streams: int, devices=None) -> Mesh:
    """A 1-D mesh "batch" for `local_streams` streams per process: on each process the
    largest number of its devices that divides `local_streams`, processes in order (so
    that a process's streams land on its own devices).

    Args:
      devices: devices to choose from (default every device of every process).
    """
    devices = list(devices if devices is not None else jax.devices())
    per_process: dict[int, list] = {}
    for d in devices:
        per_process.setdefault(d.process_index, []).append(d)
    fewest = min(len(v) for v in per_process.values())
    k = max(d for d in range(1, fewest + 1) if local_streams % d == 0)
    return Mesh(np.asarray([d for p in sorted(per_process) for d in per_process[p][:k]]), ("batch",))


def stream_batch(
    params: Params,
    frames,
    *,
    cfg: ModelConfig,
    options: StreamOptions = StreamOptions(),
    states: StreamState | None = None,
    capacity: int | None = None,
    devices=None,
) -> tuple[StreamState, FrameOutputs]:
    """B independent streams at once, sharded along the batch axis (over hosts too).

    Each stream is exactly what `stream` computes for it alone (the batch axis is a
    vmap; nothing mixes streams). The parameters are replicated.

    Args:
      frames: [B_local, T, H, W, 3] float in [0, 1]: this process's streams (all of them
        in a single process); every process passes the same B_local, T, H, W. (A global
        jax.Array [P * B_local, ...] spanning the processes is taken as it is.)
      states: batched states from an earlier call (every leaf [P * B_local, ...], as it
        returned them), or None for new ones.
      capacity: slots per new state (default T).
      devices: devices to use (default all of every process).
    Returns:
      (states, outputs), every leaf with a leading [P * B_local] (outputs [.., T, ...]);
      global arrays over all processes when there are several: see `local_streams`.
    """
    global_input = isinstance(frames, jax.Array) and not frames.is_fully_addressable
    shape = tuple(np.shape(frames))
    if len(shape) != 5 or shape[-1] != 3:
        raise ValueError(f"frames must be [B, T, H, W, 3], got {shape}")
    b, t, h, w, _ = shape
    b_local = b // jax.process_count() if global_input else b
    mesh = batch_mesh(b_local, devices)
    batched, replicated = NamedSharding(mesh, PartitionSpec("batch")), NamedSharding(mesh, PartitionSpec())
    if global_input:
        frames = jax.device_put(frames, batched)
    elif jax.process_count() > 1:
        # Each process's rows onto its own devices of the global batch.
        b = b_local * len({d.process_index for d in mesh.devices.flat})
        frames = jax.make_array_from_process_local_data(batched, np.asarray(frames, np.float32), (b, t, h, w, 3))
    else:
        frames = jax.device_put(jnp.asarray(frames, jnp.float32), batched)
    own_states = states is None
    if own_states:
        # Made in place: each device fills only its own streams' states (no B copies
        # on one device first), and the scan then takes them over (donated).
        size = capacity if capacity is not None else t

        def make():
            one = init_state(cfg, (h, w), size, options.kv_dtype)
            return jax.tree.map(lambda a: jnp.broadcast_to(a, (b,) + a.shape), one)

        states = jax.jit(make, out_shardings=batched)()
    check_fits(states, t, options)
    options = resolve_options(options, cfg, (h, w), states.capacity)
    # The scan takes its states over: a caller's are copied (once, by this put), so they stay usable.
    states = jax.device_put(states, batched, may_alias=own_states)
    params = jax.device_put(params, replicated)
    return _scan_batch(params, states, frames, cfg=cfg, options=options, mesh=mesh)


def local_streams(tree):
    """This process's rows of `stream_batch`'s results, as NumPy (every row in a single
    process): each leaf [B_local, ...] in the order the process passed its streams."""

    def local(a):
        if not isinstance(a, jax.Array) or a.is_fully_addressable:
            return np.asarray(a)
        rows = {}
        for shard in a.addressable_shards:
            start = shard.index[0].start or 0
            rows.setdefault(start, np.asarray(shard.data))
        return np.concatenate([rows[s] for s in sorted(rows)])

    return jax.tree.map(local, tree)
