"""Training clips: the `Dataset` protocol the trainer reads, and its sources.

A dataset is anything with `clip(index) -> Clip`: deterministic in the index (a resumed
run reads the same clips in the same order), all clips of one size. Sources here:
  - `SceneDataset`: the procedural rooms of `rvggt_jax.data.scenes`, rendered when asked;
  - `SequenceDataset`: clips cut from any list of sequences with ground truth, a user's
    own or what the evaluation loaders read (`eval_sequence`).
Clips are strided runs of a sequence (mostly in order, some shuffled, as StreamVGGT's
data mixes both) with one colour jitter drawn per clip.
"""

import collections
import concurrent.futures
import dataclasses
import queue
import threading
from collections.abc import Callable
from collections.abc import Sequence as Seq
from typing import Protocol

import cv2
import numpy as np

from rvggt_jax.config import DEFAULT_MAX_TURN
from rvggt_jax.data import scenes
from rvggt_jax.pose import rotation_angle_deg


@dataclasses.dataclass(frozen=True)
class Clip:
    """S frames with ground truth.

    Attributes:
      images: uint8 [S, H, W, 3] RGB.
      depth: float32 [S, H, W] z-depth, 0 where unknown.
      c2w: float64 [S, 4, 4] camera-to-world, OpenCV axes.
      intrinsics: float64 [S, 3, 3] pinhole K.
    """

    images: np.ndarray
    depth: np.ndarray
    c2w: np.ndarray
    intrinsics: np.ndarray


class Dataset(Protocol):
    """What the trainer reads: clip(index) is the same Clip for the same index, and
    every clip has `frames` frames of `size` = (H, W)."""

    frames: int
    size: tuple[int, int]

    def clip(self, index: int) -> Clip: ...


MAX_TURN = DEFAULT_MAX_TURN  # degrees: no clip frame looks further away from frame 0 than this


def turn_from_first(c2w: np.ndarray) -> np.ndarray:
    """float64 [S] degrees each camera of c2w [S, 4, 4] is rotated from camera 0."""
    return rotation_angle_deg(np.einsum("ji,sjk->sik", c2w[0, :3, :3], c2w[:, :3, :3]))


@dataclasses.dataclass(frozen=True)
class ClipCut:
    """How a clip is cut from its sequence (`cut_clip`).

    Attributes:
      max_stride: a clip takes every 1st to max_stride-th frame of its sequence.
      shuffled: the probability that the frames after the first are shuffled.
      max_turn: degrees no clip frame is turned from its first.
      revisits: the probability that a clip is cut as retrieval hands a streamed frame its
        history (`revisit_clip`): frames from anywhere earlier in the walk that see what
        the first saw, not a run of neighbours. 0 (the default) draws nothing for it, so
        a run without it cuts the clips it always cut.
    """

    max_stride: int = 4
    shuffled: float = 0.2
    max_turn: float = MAX_TURN
    revisits: float = 0.0


def cut_clip(seq: scenes.Sequence, frames: int, rng: np.random.Generator, cut: ClipCut = ClipCut()) -> Clip:
    """`frames` frames of seq at a random stride from a random start (shuffled after the
    first with probability `cut.shuffled`), or with probability `cut.revisits` a revisit
    clip (`revisit_clip`), with one colour jitter for the whole clip.

    Every frame shares view with frame 0: no camera is turned more than `cut.max_turn`
    degrees from it (a few strides and starts are drawn until one fits; else the
    slowest, stride 1). Poses are relative to frame 0, so a frame that sees none of what
    frame 0 saw has a pose the images cannot tell: on walks turning 150 degrees a clip
    the camera loss learned only the mean pose."""
    idx = revisit_clip(seq.c2w, frames, rng, cut.max_turn) if cut.revisits and rng.uniform() < cut.revisits else None
    if idx is None:  # a run of neighbours (also where no revisit clip fits)
        idx = _neighbour_run(seq.c2w, frames, rng, cut)
    return Clip(jitter(seq.images[idx], rng), seq.depth[idx], seq.c2w[idx], seq.intrinsics[idx])


def _neighbour_run(c2w: np.ndarray, frames: int, rng: np.random.Generator, cut: ClipCut) -> np.ndarray:
    """int [frames] indices into a walk with cameras c2w [N, 4, 4]: a strided run within
    `cut.max_turn` of its first frame (`cut_clip`'s docstring), shuffled after the first
    with probability `cut.shuffled`."""
    total = len(c2w)
    longest = max(1, min(cut.max_stride, (total - 1) // max(frames - 1, 1)))
    for _ in range(16):
        stride = int(rng.integers(1, longest + 1))
        start = int(rng.integers(0, total - stride * (frames - 1)))
        idx = start + stride * np.arange(frames)
        if turn_from_first(c2w[idx]).max() <= cut.max_turn:
            break
    else:  # no draw fits: the least turning run of stride 1
        starts = np.arange(total - frames + 1)
        start = int(starts[np.argmin([turn_from_first(c2w[s : s + frames]).max() for s in starts])])
        idx = start + np.arange(frames)
    if rng.uniform() < cut.shuffled:
        idx = np.concatenate([idx[:1], rng.permutation(idx[1:])])
    return idx


def revisit_clip(c2w: np.ndarray, frames: int, rng: np.random.Generator, max_turn: float) -> np.ndarray | None:
    """int [frames] ascending frame indices of a walk with cameras c2w [N, 4, 4], or None
    where no first frame has `frames - 1` later ones within `max_turn` degrees of it.

    A streamed frame's history under retrieval is the anchor and frames picked for what
    they see, wherever they are in time: on a walk that loops, the same place a lap
    earlier. A clip of such frames (a first frame, then `frames - 1` of the later frames
    that look where it looks, drawn at random from the whole rest of the walk, in time
    order) trains the model on the gaps retrieval makes, which runs of neighbours never
    show it."""
    rotations = c2w[:, :3, :3]
    turn = rotation_angle_deg(np.einsum("aji,bjk->abik", rotations, rotations))  # [N, N] degrees
    later = np.triu(turn <= max_turn, k=1)  # later[i, j]: j > i looks within max_turn of i
    firsts = np.flatnonzero(later.sum(axis=1) >= frames - 1)
    if not len(firsts):
        return None
    first = int(rng.choice(firsts))
    rest = rng.choice(np.flatnonzero(later[first]), frames - 1, replace=False)
    return np.concatenate([[first], np.sort(rest)]).astype(np.int64)


def jitter(images: np.ndarray, rng: np.random.Generator, strength: float = 0.3) -> np.ndarray:
    """uint8 [S, H, W, 3]: one brightness, contrast, saturation and hue shift for all
    frames of a clip (StreamVGGT's `SeqColorJitter` draws once per clip), and a slight blur
    half the time."""
    x = images.astype(np.float32) / 255.0
    b, c, s = rng.uniform(1 - strength, 1 + strength, 3)
    x = x * b
    mean = x.mean(axis=(1, 2, 3), keepdims=True)
    x = (x - mean) * c + mean
    grey = x.mean(-1, keepdims=True)
    x = (x - grey) * s + grey
    x = x[..., rng.permutation(3)] if rng.uniform() < 0.1 else x  # a rare channel swap: hue variety
    out = np.clip(x * 255 + 0.5, 0, 255).astype(np.uint8)
    if rng.uniform() < 0.5:
        sigma = rng.uniform(0.3, 0.9)
        out = np.stack([cv2.GaussianBlur(f, (0, 0), sigma) for f in out])
    return out


# Keys a run's data record (`rvggt train`'s checkpoint) gained after runs were saved
# without them, and the value such a run had: a resume fills them in before comparing.
RECORD_DEFAULTS = {"interleave": 16, "revisits": 0.0}


# Seconds the render worker waits for work before it ends (`SceneDataset._serve`).
RENDER_IDLE_SECONDS = 5.0


class SceneDataset:
    """Clips from procedural rooms: sequence i is a room and a walk of `sequence_length`
    frames (seed `seed * 1_000_003 + i`), cut into `per_sequence` clips.

    Consecutive clips come from different rooms: clip indices run in blocks of
    `interleave * per_sequence`, and clip j of block b is cut from sequence
    b * interleave + j mod interleave. A batch and the steps around it then mix
    `interleave` rooms. (Clips in room order, 24 in a row from one room, let the optimiser
    chase one room for 12 steps at a time; what generalises across that sequence is the
    average room, and runs collapsed to it: BENCHMARKS.md, "The trained model".)

    Sequences are rendered when first needed and the ones in use are kept; `prefetch(index)`
    queues the sequences of the next block on one background thread, so a step rarely
    waits and rendering never takes more than one core's share.
    """

    def __init__(
        self,
        seed: int,
        frames: int,
        size: tuple[int, int],
        sequence_length: int = 48,
        per_sequence: int = 24,
        cut: ClipCut = ClipCut(),
        interleave: int = 16,
    ):
        self.seed, self.frames, self.size = seed, frames, (int(size[0]), int(size[1]))
        self.sequence_length, self.per_sequence, self.cut = sequence_length, per_sequence, cut
        self.interleave = max(1, int(interleave))
        self._cache: collections.OrderedDict[int, scenes.Sequence] = collections.OrderedDict()
        self._keep = 2 * self.interleave + 2  # this block's rooms and the next block's
        self._lock = threading.Lock()
        self._pending: dict[int, concurrent.futures.Future] = {}
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._worker: threading.Thread | None = None

    def sequence_seed(self, i: int) -> int:
        return self.seed * 1_000_003 + i

    def sequence_of(self, index: int) -> int:
        """The sequence clip `index` is cut from (the class docstring's interleaving)."""
        block, j = divmod(index, self.interleave * self.per_sequence)
        return block * self.interleave + j % self.interleave

    def _serve(self) -> None:
        """The render worker: a daemon thread, so a process that ends (a finished or
        interrupted run) never waits for the renders still queued. It ends once nothing
        is queued for RENDER_IDLE_SECONDS (the next prefetch starts another), so a
        dataset no one uses any more is not kept alive, with its rendered rooms, by it."""
        while True:
            try:
                i, future = self._queue.get(timeout=RENDER_IDLE_SECONDS)
            except queue.Empty:
                with self._lock:  # prefetch queues under this lock: nothing can slip in
                    if self._queue.empty():
                        self._worker = None
                        return
                continue
            if future.set_running_or_notify_cancel():
                try:
                    future.set_result(self._render(i))
                except BaseException as e:  # handed to the step that needs it
                    future.set_exception(e)

    def _render(self, i: int) -> scenes.Sequence:
        return scenes.sequence(self.sequence_seed(i), self.sequence_length, self.size, laps=self._laps(i))

    def _sequence(self, i: int) -> scenes.Sequence:
        with self._lock:
            if i in self._cache:
                self._cache.move_to_end(i)
                return self._cache[i]
            pending = self._pending.get(i)
        try:
            seq = pending.result() if pending is not None else self._render(i)
        finally:  # a failed render is tried again when next asked for
            with self._lock:
                self._pending.pop(i, None)
        with self._lock:
            self._cache[i] = seq
            self._cache.move_to_end(i)
            while len(self._cache) > self._keep:
                self._cache.popitem(last=False)
        return seq

    def _laps(self, i: int) -> float:
        """Laps of sequence i's walk: 0.25-1.5 over 48 frames (2-11 degrees of turn a
        frame), from a slow walk to one as fast as the validation loops' 15 degrees a frame
        at stride 2; each clip is cut to stay within `max_turn` of its first frame."""
        return float(np.random.default_rng([self.seed, i, 17]).uniform(0.25, 1.5) * self.sequence_length / 48)

    def prefetch(self, index: int) -> None:
        """Queue the rendering of clip `index`'s sequence and of the one a block later."""
        for i in (self.sequence_of(index), self.sequence_of(index + self.interleave * self.per_sequence)):
            with self._lock:
                if i in self._cache or i in self._pending:
                    continue
                future: concurrent.futures.Future = concurrent.futures.Future()
                self._pending[i] = future
                if self._worker is None:
                    self._worker = threading.Thread(target=self._serve, name="render", daemon=True)
                    self._worker.start()
                self._queue.put((i, future))

    def clip(self, index: int) -> Clip:
        seq = self._sequence(self.sequence_of(index))
        rng = np.random.default_rng([self.seed, index, 3])
        return cut_clip(seq, self.frames, rng, self.cut)


class SequenceDataset:
    """Clips cut from given sequences (each a `scenes.Sequence`: images, depth, c2w,
    intrinsics at one size): clip i comes from sequence i mod len, deterministic by seed.
    `load` (optional) turns an entry into a Sequence when first used."""

    def __init__(
        self,
        sequences: Seq,
        frames: int,
        seed: int = 0,
        cut: ClipCut = ClipCut(),
        load: Callable[[object], scenes.Sequence] | None = None,
    ):
        if not sequences:
            raise ValueError("a SequenceDataset needs at least one sequence")
        self.sequences, self.frames, self.seed = list(sequences), frames, seed
        self.cut, self.load = cut, load
        first = self._get(0)
        self.size = tuple(first.images.shape[1:3])

    def _get(self, i: int) -> scenes.Sequence:
        entry = self.sequences[i]
        if self.load is not None and not isinstance(entry, scenes.Sequence):
            entry = self.sequences[i] = self.load(entry)
        if len(entry.images) < self.frames:
            raise ValueError(f"sequence {i} has {len(entry.images)} frames, fewer than a clip's {self.frames}")
        return entry

    def clip(self, index: int) -> Clip:
        seq = self._get(index % len(self.sequences))
        rng = np.random.default_rng([self.seed, index, 5])
        return cut_clip(seq, self.frames, rng, self.cut)


def resize_sequence(seq: scenes.Sequence, size: tuple[int, int]) -> scenes.Sequence:
    """seq at size (H, W): images resized (area), depth by nearest neighbour, K scaled."""
    h, w = size
    H, W = seq.images.shape[1:3]
    images = np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in seq.images])
    depth = np.stack([cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST) for d in seq.depth])
    k = seq.intrinsics.copy()
    k[:, 0] *= w / W
    k[:, 1] *= h / H
    return scenes.Sequence(images, depth.astype(np.float32), seq.c2w, k)


def eval_sequence(seq) -> scenes.Sequence:
    """An evaluation loader's reconstruction sequence (`rvggt_jax.eval.datasets`: frames
    with `image`, `pts3d`, `valid`, `c2w`, `intrinsics`, e.g. `seven_scenes`, `nrgbd`) as a
    training Sequence: the z-depth is each valid point's depth in its own camera."""
    images, depths, c2ws, ks = [], [], [], []
    for frame in seq:
        c2w = np.asarray(frame["c2w"], np.float64)
        w2c = np.linalg.inv(c2w)
        z = np.einsum("j,hwj->hw", w2c[2, :3], np.asarray(frame["pts3d"], np.float64)) + w2c[2, 3]
        valid = np.asarray(frame["valid"], bool) & (z > 0)
        images.append(np.clip(np.asarray(frame["image"]) * 255 + 0.5, 0, 255).astype(np.uint8))
        depths.append(np.where(valid, z, 0.0).astype(np.float32))
        c2ws.append(c2w)
        k = np.asarray(frame["intrinsics"], np.float64).copy()
        k[:2, 2] += 0.5  # the loaders put pixel (u, v) at u, the losses at its centre u + 0.5
        ks.append(k)
    return scenes.Sequence(np.stack(images), np.stack(depths), np.stack(c2ws), np.stack(ks))
