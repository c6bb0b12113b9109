"""Training: one jitted step (forward, loss, AdamW), data parallel over every device.

The step is pure: (TrainState, batch, lr) -> (TrainState, LossTerms), the learning rate
computed on the host from the schedule, so the compiled step does not depend on it. The
batch's leading axis (clips) is sharded over a one-axis `Mesh` of all devices ("data"),
parameters and optimiser state are replicated, so XLA all-reduces the gradients; several processes
(`jax.distributed`, as `rvggt batch` joins them) each feed their own slice of the
global batch. Which clips a step reads depends on the step number only
(`clip_indices`), so a resumed run reads what the uninterrupted one would have.
"""

import dataclasses
import fnmatch
import functools
from collections.abc import Iterator

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from rvggt_jax import shapes
from rvggt_jax.config import ModelConfig
from rvggt_jax.data.clips import Clip, Dataset
from rvggt_jax.params import Params, flatten, unflatten
from rvggt_jax.training.clip import ClipOptions, forward_clip
from rvggt_jax.training.losses import LOSS_WEIGHTS, LossTerms, clip_loss, normalise_clip


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Hyper-parameters of a run (static under jit).

    Attributes:
      steps: optimiser steps of the whole run (the schedule's length).
      batch: clips per step, over all devices and processes.
      lr: peak learning rate; warmup: its linear warm-up as a fraction of `steps`;
        min_lr: the cosine's floor as a fraction of lr.
      weight_decay: AdamW's, on parameters of 2 or more dimensions only.
      betas: AdamW's (StreamVGGT's 0.9, 0.95).
      clip_norm: global gradient-norm clipping.
      dtype: matmul dtype of the forward ("float32" or "bfloat16"; weights stay float32).
      remat: recompute each layer in the backward pass (`jax.checkpoint`).
      camera_delta: Huber width of the camera loss (None: L1, VGGT's).
      loss_weights: the camera, depth and point losses' weights in the total.
      freeze: glob patterns of parameter names ("camera_head/*") that do not train.
      seed: initialisation and data seed.
    """

    steps: int = 1000
    batch: int = 2
    lr: float = 3e-4
    warmup: float = 0.05
    min_lr: float = 0.01
    weight_decay: float = 0.05
    betas: tuple[float, float] = (0.9, 0.95)
    clip_norm: float = 1.0
    dtype: str = "float32"
    remat: bool = False
    camera_delta: float | None = None
    loss_weights: tuple[float, float, float] = LOSS_WEIGHTS
    freeze: tuple[str, ...] = ()
    seed: int = 0

    def compiled_part(self) -> "TrainConfig":
        """This config with the fields the host applies (`HOST_FIELDS`) set to their
        defaults: the compiled step sees only this, so runs that differ in those share one
        compilation (in a process, and through JAX's persistent cache across processes)."""
        defaults = {f.name: f.default for f in dataclasses.fields(self) if f.name in HOST_FIELDS}
        return dataclasses.replace(self, **defaults)


HOST_FIELDS = ("steps", "lr", "warmup", "min_lr", "seed")  # the schedule and the data seed: applied on the host


@flax.struct.dataclass
class TrainState:
    """step: int32 []; params: the model's pytree (float32); opt_state: optax's."""

    step: jax.Array
    params: Params
    opt_state: optax.OptState


def frozen_mask(params: Params, patterns: tuple[str, ...]) -> Params:
    """bool pytree like params: True where a leaf's name ("aggregator/frame_blocks/...")
    matches one of `patterns`. A pattern that matches nothing is an error (a typo would
    otherwise train everything)."""
    names = list(flatten(params))
    for pattern in patterns:
        if not any(fnmatch.fnmatchcase(n, pattern) for n in names):
            raise ValueError(f"--freeze {pattern!r} matches no parameter (names look like {names[0]!r})")
    return unflatten({n: any(fnmatch.fnmatchcase(n, p) for p in patterns) for n in names})


def schedule(tc: TrainConfig) -> optax.Schedule:
    """Linear warm-up from 0 to lr, then a half cosine to min_lr * lr at `steps`."""
    warm = max(1, int(round(tc.warmup * tc.steps)))
    return optax.warmup_cosine_decay_schedule(0.0, tc.lr, warm, max(tc.steps, warm + 1), tc.lr * tc.min_lr)


def optimiser(tc: TrainConfig, params: Params) -> optax.GradientTransformation:
    """Clipping, then AdamW (decay on >= 2-d leaves) without its learning rate: optax's
    `adamw` is this chain followed by a scale by -lr, which `train_step` applies with the
    step's rate (`schedule`, computed on the host). Frozen leaves get zero updates."""
    frozen = frozen_mask(params, tc.freeze)
    decay = jax.tree.map(lambda p, f: p.ndim >= 2 and not f, params, frozen)
    train = optax.chain(
        optax.clip_by_global_norm(tc.clip_norm),
        optax.scale_by_adam(b1=tc.betas[0], b2=tc.betas[1]),
        optax.add_decayed_weights(tc.weight_decay, mask=decay),
    )
    labels = jax.tree.map(lambda f: "frozen" if f else "train", frozen)
    return optax.multi_transform({"train": train, "frozen": optax.set_to_zero()}, labels)


def init_state(tc: TrainConfig, params: Params) -> TrainState:
    return TrainState(jnp.int32(0), params, _optimiser_init(tc, params))


@functools.partial(jax.jit, static_argnums=0)
def _optimiser_init(tc: TrainConfig, params: Params) -> optax.OptState:
    """The optimiser's state as one program (eagerly, its zeros compile one per leaf shape),
    compiled once per config and parameter shapes."""
    return optimiser(tc, params).init(params)


@flax.struct.dataclass
class Batch:
    """images uint8 [B, S, H, W, 3]; depth float32 [B, S, H, W]; c2w float32 [B, S, 4, 4];
    intrinsics float32 [B, S, 3, 3]."""

    images: jax.Array
    depth: jax.Array
    c2w: jax.Array
    intrinsics: jax.Array


def batch_of(clips: list[Clip]) -> Batch:
    return Batch(
        images=np.stack([c.images for c in clips]),
        depth=np.stack([c.depth for c in clips]).astype(np.float32),
        c2w=np.stack([c.c2w for c in clips]).astype(np.float32),
        intrinsics=np.stack([c.intrinsics for c in clips]).astype(np.float32),
    )


def loss_of(params: Params, batch: Batch, cfg: ModelConfig, tc: TrainConfig) -> tuple[jax.Array, LossTerms]:
    """The batch's mean loss (total, terms) of `params`."""
    options = ClipOptions(dtype=tc.dtype, kv_dtype=tc.dtype, attention="xla", remat=tc.remat, detach_pose=True)

    def one(images, depth, c2w, k):
        targets = normalise_clip(depth, c2w, k)
        outputs = forward_clip(params, images.astype(jnp.float32) / 255.0, cfg=cfg, options=options)
        return clip_loss(outputs, targets, tc.camera_delta, tc.loss_weights)

    with shapes.strict_dtypes():  # the test session's dtype check (optax's update stays outside)
        terms = jax.tree.map(jnp.mean, jax.vmap(one)(batch.images, batch.depth, batch.c2w, batch.intrinsics))
    return terms.total, terms


def train_step(
    state: TrainState, batch: Batch, lr: jax.Array, cfg: ModelConfig, tc: TrainConfig
) -> tuple[TrainState, LossTerms]:
    """One optimiser step on `batch` at learning rate lr (float32 [], `schedule(tc)(step)`)."""
    (_, terms), grads = jax.value_and_grad(loss_of, has_aux=True)(state.params, batch, cfg, tc)
    updates, opt_state = optimiser(tc, state.params).update(grads, state.opt_state, state.params)
    updates = jax.tree.map(lambda u: -lr * u, updates)
    return TrainState(state.step + 1, optax.apply_updates(state.params, updates), opt_state), terms


@functools.lru_cache(maxsize=8)
def _compiled_step(cfg: ModelConfig, tc: TrainConfig, replicated: NamedSharding, sharded: NamedSharding):
    """The jitted `train_step`, one per (config, compiled part of the training config,
    mesh) in a process: a resumed or repeated run in the same process (tests, notebooks)
    reuses its compilation."""
    return jax.jit(
        lambda s, b, lr: train_step(s, b, lr, cfg, tc),
        in_shardings=(replicated, sharded, replicated),
        out_shardings=(replicated, replicated),
        donate_argnums=(0,),
    )


class Trainer:
    """The step compiled for the mesh of all devices, and the data it reads."""

    def __init__(self, cfg: ModelConfig, tc: TrainConfig, dataset: Dataset):
        if tc.batch % jax.device_count():
            raise ValueError(f"--batch {tc.batch} must be a multiple of the {jax.device_count()} devices")
        self.cfg, self.tc, self.dataset = cfg, tc, dataset
        self.mesh = Mesh(np.asarray(jax.devices()), ("data",))
        self.replicated = NamedSharding(self.mesh, P())
        self.sharded = NamedSharding(self.mesh, P("data"))
        self._step = _compiled_step(cfg, tc.compiled_part(), self.replicated, self.sharded)
        self._lr = schedule(tc)

    def place(self, state: TrainState) -> TrainState:
        """The state replicated over the mesh."""
        return jax.device_put(state, self.replicated)

    def clip_indices(self, step: int) -> list[int]:
        """This process's clips of `step`: its contiguous share of clips step*B .. step*B + B - 1."""
        share = self.tc.batch // jax.process_count()
        first = step * self.tc.batch + jax.process_index() * share
        return list(range(first, first + share))

    def batch(self, step: int) -> Batch:
        prefetch = getattr(self.dataset, "prefetch", None)
        if prefetch is not None:  # this process's clips of the step after next (interleaved: several rooms)
            for index in self.clip_indices(step + 2):
                prefetch(index)
        local = batch_of([self.dataset.clip(i) for i in self.clip_indices(step)])
        if jax.process_count() == 1:
            return jax.device_put(local, self.sharded)
        return jax.tree.map(lambda a: jax.make_array_from_process_local_data(self.sharded, a), local)

    def step(self, state: TrainState, batch: Batch, n: int) -> tuple[TrainState, LossTerms]:
        """Step n (= state.step: 0 for the first update, as optax's schedules count) at
        the schedule's rate for it, computed here (no device round trip)."""
        return self._step(state, batch, np.float32(self._lr(n)))

    def run(self, state: TrainState, until: int) -> Iterator[tuple[TrainState, LossTerms]]:
        """Steps from state.step to `until`, yielding after each."""
        for n in range(int(state.step), until):
            state, terms = self.step(state, self.batch(n), n)
            yield state, terms
