"""Pose-aware spatial memory (RetrieveVGGT `KVRepository.update_pose` and periodic KV
compression; traced against the official code by the fixtures' `spatial_memory_trace.json`)
as static-shape state updates.

Every history slot carries its frame's position, viewing direction and grid cell
[ix, iy, iz, dir_bin]; a region is a distinct cell. The grid is an automatic bounding-
box grid: frames sit in cell (0, 0, 0) until `warmup` poses are seen, then the grow-
only bounding box is cut into cells of side max(diameter / K, 0.05); it is refreshed
every `grid_update` poses (all frames re-gridded only if the side changed by > 50%,
otherwise later frames use the new grid and earlier cells are left as they were: the
official behaviour). Compression tombstones frames of over-full regions by stride
sampling; tombstoned slots keep their metadata until the slot is reused.

A pose that is not finite joins no region and never touches the grid.
"""

import dataclasses
import functools
from typing import Literal

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from rvggt_jax.pose import quat_to_mat
from rvggt_jax.shapes import Array, Bool, Float, Int

NO_CELL = -(2**30)
PoseReading = Literal["reference", "camera"]


@dataclasses.dataclass(frozen=True)
class SpatialConfig:
    """Static settings (defaults: the official argparse defaults).

    Attributes:
      pose_aware: run the periodic compression (the official `use_pose_aware` +
        `use_kv_compression`; off in every published script).
      pose_reading: "reference" reads the pose vector as the official code does
        (position = pose_enc[0:3], the w2c translation; direction from pose_enc[3:7]
        read as (w, x, y, z), the third column of R); "camera" uses the camera centre
        -R^T t and the true optical axis R^T e_z from the (x, y, z, w) quaternion.
      grid_k: the bounding box's diameter is cut into grid_k cells per side (K).
      dir_bins: viewing-direction bins of the azimuth (D).
      warmup: finite poses before the first grid (frames sit in cell 0 until then).
      grid_update: the grid is refreshed every this many finite poses.
      compression_interval, compression_start: compression runs every interval frames
        from `compression_start` on (with `pose_aware`).
      protect_recent: the newest frames never compressed or evicted.
      cap_ratio: region cap = mean region occupancy x cap_ratio.
      delete_ratio: an over-full region keeps max(2, int(n (1 - delete_ratio))) frames.
      min_kv_ratio: compression runs only while live frames >= total x min_kv_ratio.
      min_compressible: and only with at least this many eligible frames.
    """

    pose_aware: bool = False
    pose_reading: PoseReading = "reference"
    grid_k: int = 3
    dir_bins: int = 4
    warmup: int = 50
    grid_update: int = 100
    compression_interval: int = 200
    compression_start: int = 200
    protect_recent: int = 50
    cap_ratio: float = 1.0
    delete_ratio: float = 0.5
    min_kv_ratio: float = 0.2
    min_compressible: int = 10

    def __post_init__(self):
        if self.pose_reading not in ("reference", "camera"):
            raise ValueError(f"pose_reading must be 'reference' or 'camera', got {self.pose_reading!r}")


@flax.struct.dataclass
class SpatialMemory:
    """Attributes:
    position: float32 [C, 3] per slot.
    direction: float32 [C, 3] per slot (unit viewing direction).
    has_pose: bool [C] slot's pose was finite (it belongs to a region).
    cell: int32 [C, 4] grid cell [ix, iy, iz, dir_bin] of each slot.
    bbox_min, bbox_max: float32 [3] grow-only bounding box of every finite position.
    num_poses: int32 [] finite poses seen (the grid schedule counts these).
    grid_origin: float32 [3]; grid_size: float32 [] (0 = no grid yet).
    """

    position: Float[Array, "slots 3"]
    direction: Float[Array, "slots 3"]
    has_pose: Bool[Array, " slots"]
    cell: Int[Array, "slots 4"]
    bbox_min: Float[Array, "3"]
    bbox_max: Float[Array, "3"]
    num_poses: Int[Array, ""]
    grid_origin: Float[Array, "3"]
    grid_size: Float[Array, ""]


def init_memory(capacity: int) -> SpatialMemory:
    return SpatialMemory(
        position=jnp.zeros((capacity, 3), jnp.float32),
        direction=jnp.zeros((capacity, 3), jnp.float32),
        has_pose=jnp.zeros((capacity,), bool),
        cell=jnp.full((capacity, 4), NO_CELL, jnp.int32),
        bbox_min=jnp.zeros((3,), jnp.float32),
        bbox_max=jnp.zeros((3,), jnp.float32),
        num_poses=jnp.zeros((), jnp.int32),
        grid_origin=jnp.zeros((3,), jnp.float32),
        grid_size=jnp.zeros((), jnp.float32),
    )


def read_pose(pose_enc: jax.Array, reading: PoseReading) -> tuple[jax.Array, jax.Array]:
    """pose_enc [9] -> (position [3], direction [3])."""
    if reading == "reference":
        w, x, y, z = pose_enc[3], pose_enc[4], pose_enc[5], pose_enc[6]
        axis = jnp.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
        norm = jnp.linalg.norm(axis)
        return pose_enc[:3], jnp.where(norm > 1e-6, axis / jnp.where(norm > 0, norm, 1.0), axis)
    rot = quat_to_mat(pose_enc[3:7])  # world-to-camera
    return -rot.T @ pose_enc[:3], rot[2]  # camera centre; optical axis R^T e_z


def _cells(position, direction, origin, size, dir_bins):
    """int32 [..., 4] cells of positions/directions [..., 3]."""
    has_grid = size > 0
    ijk = jnp.floor((position - origin) / jnp.where(has_grid, size, 1.0)).astype(jnp.int32)
    ijk = jnp.where(has_grid, ijk, 0)
    az = jnp.arctan2(direction[..., 2], direction[..., 0])
    az = jnp.where(az < 0, az + 2 * np.pi, az)
    dbin = jnp.minimum((az / (2 * np.pi / dir_bins)).astype(jnp.int32), dir_bins - 1)
    return jnp.concatenate([ijk, dbin[..., None]], axis=-1)


def _grid_params(mem, grid_k):
    """New (origin, size, ok) from the bounding box; ok False if the box is degenerate."""
    diameter = jnp.linalg.norm(mem.bbox_max - mem.bbox_min)
    ok = diameter >= 1e-6
    size = jnp.maximum(diameter / grid_k, 0.05).astype(jnp.float32)
    return mem.bbox_min, size, ok


def record_pose(
    mem: SpatialMemory, cfg: SpatialConfig, slot: jax.Array, pose_enc: jax.Array, stored: jax.Array
) -> SpatialMemory:
    """Records the current frame's position, direction and cell in `slot`, grows the
    bounding box and rebuilds the grid when the schedule says so (warm-up, then every
    `grid_update` finite poses; earlier cells are re-gridded only if the cell side
    changed by more than 50%). A non-finite pose joins no region and touches nothing.

    Args:
      mem: spatial memory.
      cfg: static settings.
      slot: int32 [] slot of the current frame (out of range: not cached, no record).
      pose_enc: float32 [9] predicted pose.
      stored: bool [C] slots whose metadata exists (including this one): re-gridded.
    """
    position, direction = read_pose(pose_enc.astype(jnp.float32), cfg.pose_reading)
    finite = jnp.all(jnp.isfinite(pose_enc))
    first = mem.num_poses == 0
    n = mem.num_poses + finite.astype(jnp.int32)
    bbox_min = jnp.where(finite, jnp.where(first, position, jnp.minimum(mem.bbox_min, position)), mem.bbox_min)
    bbox_max = jnp.where(finite, jnp.where(first, position, jnp.maximum(mem.bbox_max, position)), mem.bbox_max)
    mem = mem.replace(
        position=mem.position.at[slot].set(jnp.where(finite, position, 0.0), mode="drop"),
        direction=mem.direction.at[slot].set(jnp.where(finite, direction, 0.0), mode="drop"),
        has_pose=mem.has_pose.at[slot].set(finite, mode="drop"),
        bbox_min=bbox_min,
        bbox_max=bbox_max,
        num_poses=n,
    )
    origin, size, ok = _grid_params(mem, cfg.grid_k)
    at_warmup = finite & (n == cfg.warmup)
    at_update = finite & (n > cfg.warmup) & (n % cfg.grid_update == 0)
    change = (at_warmup | at_update) & ok
    old = mem.grid_size
    new_origin = jnp.where(change, origin, mem.grid_origin)
    new_size = jnp.where(change, size, old)
    grew = (old > 0) & (jnp.abs(new_size - old) / (old + 1e-6) > 0.5)
    regrid = at_warmup | (at_update & ok & grew)
    mem = mem.replace(grid_origin=new_origin, grid_size=new_size)
    all_cells = _cells(mem.position, mem.direction, new_origin, new_size, cfg.dir_bins)
    own = _cells(position, direction, new_origin, new_size, cfg.dir_bins)
    cell = jnp.where((regrid & stored & mem.has_pose)[:, None], all_cells, mem.cell)
    cell = cell.at[slot].set(jnp.where(finite, own, NO_CELL), mode="drop")
    return mem.replace(cell=cell)


@functools.cache
def _stride_keep_table(max_n: int, delete_ratio: float) -> np.ndarray:
    """bool [max_n + 1, max_n]: ranks kept when a region of n frames is thinned.

    n_keep = max(2, int(n (1 - delete_ratio))); kept ranks = round(i (n-1)/(n_keep-1))
    with Python's float64 round-half-to-even, tabulated on the host.
    """
    t = np.zeros((max_n + 1, max(max_n, 1)), bool)
    for n in range(1, max_n + 1):
        n_keep = max(2, int(n * (1 - delete_ratio)))
        if n <= n_keep:
            t[n, :n] = True
            continue
        step = (n - 1) / (n_keep - 1)
        for i in range(n_keep):
            t[n, int(round(i * step))] = True
    return t


def thin_regions(
    cfg: SpatialConfig, cell: jax.Array, eligible: jax.Array, frame_ids: jax.Array, cap_ratio: float | None = None
) -> jax.Array:
    """bool [C]: slots to tombstone so that no region holds more than its share.

    Regions are distinct cells among the `eligible` slots (bool [C]); cap = mean
    occupancy x cap_ratio; a region above int(cap) keeps max(2, int(n (1 - beta)))
    frames by stride sampling over its frames in frame order.
    """
    c = cell.shape[0]
    same = jnp.all(cell[:, None, :] == cell[None, :, :], axis=-1) & eligible[:, None] & eligible[None, :]
    count = jnp.sum(same, axis=1)  # region size per eligible slot
    n_elig = jnp.sum(eligible)
    n_regions = jnp.sum(jnp.where(eligible, 1.0 / jnp.maximum(count, 1).astype(float), 0.0))
    n_regions = jnp.round(n_regions)
    ratio = cfg.cap_ratio if cap_ratio is None else cap_ratio
    cap = n_elig.astype(jnp.float32) / jnp.maximum(n_regions, 1.0) * ratio
    over = eligible & (count > jnp.floor(cap).astype(jnp.int32))
    rank = jnp.sum(same & (frame_ids[None, :] < frame_ids[:, None]), axis=1)
    table = jnp.asarray(_stride_keep_table(c, cfg.delete_ratio))
    keep = table[jnp.clip(count, 0, c), jnp.clip(rank, 0, c - 1)]
    return over & ~keep


def scheduled_compression(
    cfg: SpatialConfig, mem: SpatialMemory, live: jax.Array, frame_ids: jax.Array, total: jax.Array, anchor: int
) -> jax.Array:
    """bool [C]: the official periodic compression's tombstones after `total` frames.

    Frames without a region (non-finite pose) are never compressible (the official code
    cannot produce them). The O(C^2) region grouping runs on every frame and is selected
    where compression is due: a `lax.cond` here (which skipped it) failed to trace
    vmapped inside shard_map (`stream_batch` of bounded streams: "pvary is a
    invariant->variant collective" on the keep table, jax 0.10), and a few [C, C]
    comparisons cost nothing beside a frame of the network.
    """
    if not cfg.pose_aware:
        return jnp.zeros_like(live)
    due = (total >= cfg.compression_start) & (total % cfg.compression_interval == 0)
    due &= jnp.sum(live) >= jnp.floor(jnp.asarray(total, float) * cfg.min_kv_ratio).astype(jnp.int32)
    protect_start = jnp.maximum(anchor, total - cfg.protect_recent)
    eligible = live & mem.has_pose & (frame_ids >= anchor) & (frame_ids < protect_start)
    enough = jnp.sum(eligible) >= cfg.min_compressible
    return (due & enough) & thin_regions(cfg, mem.cell, eligible, frame_ids)


def evict_for_space(
    cfg: SpatialConfig, mem: SpatialMemory, live: jax.Array, frame_ids: jax.Array, anchor: int
) -> jax.Array:
    """bool [C]: tombstones that make room when every slot is live.

    First the region thinning over the unprotected frames; if it frees nothing, the
    oldest non-anchor frame of the most populated region. The anchor is never chosen.
    """
    c = live.shape[0]
    newest = jnp.max(jnp.where(live, frame_ids, -1))
    protect_start = jnp.maximum(anchor, newest + 1 - cfg.protect_recent)
    eligible = live & mem.has_pose & (frame_ids >= anchor) & (frame_ids < protect_start)
    thinned = (jnp.sum(eligible) >= cfg.min_compressible) & thin_regions(cfg, mem.cell, eligible, frame_ids)
    candidates = live & (frame_ids >= anchor)
    cell = jnp.where(mem.has_pose[:, None], mem.cell, NO_CELL)  # pose-less frames share one group
    same = jnp.all(cell[:, None, :] == cell[None, :, :], axis=-1) & candidates[:, None] & candidates[None, :]
    count = jnp.where(candidates, jnp.sum(same, axis=1), -1)
    biggest = count == jnp.max(count)
    # Among the most populated regions' frames, the oldest one goes.
    key = jnp.where(candidates & biggest, frame_ids, 2**30)
    victim = jnp.zeros((c,), bool).at[jnp.argmin(key)].set(True) & candidates
    return jnp.where(jnp.any(thinned), thinned, victim)


def replay_poses(cfg: SpatialConfig, poses: jax.Array, anchor: int = 1) -> dict[str, jax.Array]:
    """Feeds a pose sequence through the memory with one slot per frame (no model).

    Args:
      poses: float32 [T, 9] pose encodings, frame t in slot t.
    Returns:
      dict of per-step arrays after each frame: cell int32 [T, T, 4], tombstoned bool
      [T, T], grid_origin [T, 3], grid_size [T].
    """
    t = poses.shape[0]
    ids = jnp.arange(t, dtype=jnp.int32)

    def body(carry, x):
        mem, tomb = carry
        frame, pose = x
        frame_ids = jnp.where(ids <= frame, ids, -1)
        stored = frame_ids >= 0
        mem = record_pose(mem, cfg, frame, pose, stored)
        live = stored & ~tomb
        tomb = tomb | scheduled_compression(cfg, mem, live, frame_ids, frame + 1, anchor)
        return (mem, tomb), {
            "cell": mem.cell,
            "tombstoned": tomb,
            "grid_origin": mem.grid_origin,
            "grid_size": mem.grid_size,
        }

    carry = (init_memory(t), jnp.zeros((t,), bool))
    _, out = jax.lax.scan(body, carry, (ids, jnp.asarray(poses, jnp.float32)))
    return out
