"""Query-driven history selection (RetrieveVGGT), as static-shape JAX functions.

Every policy is a pure function of
  scores    float32 [C]  relevance of each history slot to the current frame,
  live      bool    [C]  slot holds a (non-tombstoned) frame,
  frame_ids int32   [C]  frame number of each slot (any order; -1 = empty),
  num_history int32 []   frames streamed before the current one (tombstoned included:
                         the official gate counts them),
and of static budget settings, and returns a bool [C] mask of the slots to attend.
`select_slots` turns that mask into a fixed-size [anchor + top_k] gather index.

`segment` is the official Segment Sampling (`streaming/kv_repository.py`,
`_segment_sampling`) step by step, quirks included (checked case by case against the
fixtures' `selection_cases.jsonl`); `segment-paper` follows the paper's equations. Segments are runs in frame order over
the compact list of candidates (tombstoned frames are skipped, not gaps).
"""

import dataclasses
import functools
from typing import Literal, get_args

import jax
import jax.numpy as jnp
import numpy as np

Policy = Literal["segment", "segment-paper", "topk", "window", "uniform", "random", "full"]
Threshold = Literal["mean", "mean+0.3std", "mean+0.6std"]
POLICIES: tuple[str, ...] = get_args(Policy)
THRESHOLDS = {"mean": 0.0, "mean+0.3std": 0.3, "mean+0.6std": 0.6}  # threshold = mean + w * std
SEGMENT_MAX_RATIO = 0.35  # official KVRepository default, never overridden
SEGMENT_MIN_GAP = 3  # merge segments whose start - previous end <= 3
_BIG = np.int32(2**30)


@dataclasses.dataclass(frozen=True)
class RetrievalConfig:
    """Static selection settings.

    Attributes:
      policy: one of POLICIES.
      top_k: frames retrieved beyond the anchors (budget N = anchor + top_k).
      anchor: frames 0..anchor-1 are always attended.
      threshold: segment threshold mode, one of THRESHOLDS.
      seed: seed of the `random` policy.
    """

    policy: Policy = "segment"
    top_k: int = 47
    anchor: int = 1
    threshold: Threshold = "mean+0.3std"
    seed: int = 0

    def __post_init__(self):
        if self.policy not in POLICIES:
            raise ValueError(f"policy must be one of {POLICIES}, got {self.policy!r}")
        if self.threshold not in THRESHOLDS:
            raise ValueError(f"threshold must be one of {tuple(THRESHOLDS)}, got {self.threshold!r}")
        if self.top_k < 1:
            raise ValueError(f"top_k must be >= 1, got {self.top_k}")
        if self.anchor < 0:
            raise ValueError(f"anchor must be >= 0, got {self.anchor}")

    @property
    def budget(self) -> int:
        return self.anchor + self.top_k


# ---------------------------------------------------------------------------------
# helpers on compact (frame-ordered) arrays


def _rank(key, member):
    """int32 [M]: rank of each member by ascending key, ties by position; non-members -> M."""
    m = key.shape[0]
    order = jnp.argsort(jnp.where(member, key, jnp.inf), stable=True)
    rank = jnp.zeros((m,), jnp.int32).at[order].set(jnp.arange(m, dtype=jnp.int32))
    return jnp.where(member, rank, m)


def _top_by_score(cs, member, count, later_wins_ties=False):
    """bool [M]: the `count` highest-scoring members.

    Ties keep the lower position (a stable sort, as the official Step 6), or with
    later_wins_ties the higher one: what torch.topk on CPU (libstdc++ nth_element) and
    the official np.argsort(...)[-k:] fallback do on exact ties in small arrays.
    """
    if later_wins_ties:
        return _top_by_score(cs[::-1], member[::-1], count)[::-1]
    return member & (_rank(-cs, member) < count)


@functools.cache
def _official_offsets(max_len: int, max_quota: int) -> np.ndarray:
    """int32 [max_len + 1, max_quota + 1, max_quota]: Python's int(i * ((L-1)/(q-1))).

    The official code spaces quota >= 4 samples with float64 arithmetic, which differs
    from the exact floor(i(L-1)/(q-1)) in tens of thousands of (L, q, i) cases, so the
    float64 results are tabulated on the host (a trace-time constant).
    """
    t = np.zeros((max_len + 1, max_quota + 1, max_quota), np.int32)
    for q in range(4, max_quota + 1):
        for length in range(q + 1, max_len + 1):
            step = (length - 1) / (q - 1)
            t[length, q, :q] = [int(i * step) for i in range(q)]
    return t


def _segments(cs, valid, threshold, strict):
    """Maximal above-threshold runs, then merging of runs closer than the gap.

    Returns (seg [M] int32 merged-segment id of each position or -1, start [M], end [M]
    per segment id (positions), exists [M] bool per segment id).
    """
    m = cs.shape[0]
    pos = jnp.arange(m, dtype=jnp.int32)
    above = valid & ((cs > threshold) if strict else (cs >= threshold))
    prev_above = jnp.concatenate([jnp.zeros((1,), bool), above[:-1]])
    next_above = jnp.concatenate([above[1:], jnp.zeros((1,), bool)])
    run_start = above & ~prev_above
    run_end = above & ~next_above
    # End of the latest run that ended before each position (-BIG if none).
    end_pos = jnp.where(run_end, pos, -_BIG)
    prev_end = jnp.concatenate([jnp.full((1,), -_BIG), jax.lax.cummax(end_pos)[:-1]])
    merged_start = run_start & (pos - prev_end > SEGMENT_MIN_GAP)
    seg_of = jnp.cumsum(merged_start.astype(jnp.int32)) - 1  # latest merged start <= p
    ids = jnp.clip(seg_of, 0, m - 1)
    start = jax.ops.segment_min(jnp.where(merged_start, pos, _BIG), ids, num_segments=m)
    end = jax.ops.segment_max(jnp.where(run_end & (seg_of >= 0), pos, -_BIG), ids, num_segments=m)
    exists = jnp.arange(m) <= seg_of.max()
    member = (seg_of >= 0) & (pos <= end[ids]) & valid
    return jnp.where(member, seg_of, -1), start, end, exists


def _segment_stats(cs, seg):
    """Per segment id: max score and first position of the max."""
    m = cs.shape[0]
    ids = jnp.clip(seg, 0, m - 1)
    in_seg = seg >= 0
    best = jax.ops.segment_max(jnp.where(in_seg, cs, -jnp.inf), ids, num_segments=m)
    is_peak = in_seg & (cs == best[ids])
    peak = jax.ops.segment_min(jnp.where(is_peak, jnp.arange(m), _BIG), ids, num_segments=m)
    return best, peak.astype(jnp.int32)


def _scatter_mask(m, positions, ok):
    """bool [M] with True at positions[ok] (positions of any shape)."""
    return jnp.zeros((m,), bool).at[jnp.where(ok, positions, m).ravel()].set(True, mode="drop")


def _official_segment_sampling(cs, valid, n_valid, k, top_k, threshold_w):
    """bool [M] over compact positions: the official `_segment_sampling` for topk = k."""
    m = cs.shape[0]
    pos = jnp.arange(m, dtype=jnp.int32)
    nf = jnp.maximum(n_valid, 1).astype(jnp.float32)
    mean = jnp.sum(jnp.where(valid, cs, 0.0)) / nf
    std = jnp.sqrt(jnp.sum(jnp.where(valid, jnp.square(cs - mean), 0.0)) / nf)
    threshold = mean + np.float32(threshold_w) * std
    seg, start, end, exists = _segments(cs, valid, threshold, strict=False)
    best, peak = _segment_stats(cs, seg)
    length = end - start + 1
    total = jnp.sum(jnp.where(exists, best, 0.0))
    max_per_segment = int(top_k * SEGMENT_MAX_RATIO)  # k == top_k whenever sampling runs
    raw = jnp.trunc(k.astype(jnp.float32) * best / jnp.where(total > 0, total, 1.0)).astype(jnp.int32)
    quota = jnp.maximum(1, jnp.minimum(jnp.minimum(raw, max_per_segment), length))
    quota = jnp.where(exists, quota, 0)

    ids = jnp.clip(seg, 0, m - 1)
    q_at, s_at, e_at, p_at = quota[ids], start[ids], end[ids], peak[ids]
    in_seg = seg >= 0
    # quota >= length: the whole segment; quota 1: the peak; quota 2: the peak and the
    # farther endpoint (start on a tie); quota 3: {start, peak, end} (2 if peak at an end).
    whole = in_seg & (q_at >= length[ids])
    farther = jnp.where(p_at - s_at >= e_at - p_at, s_at, e_at)
    picked = whole | (in_seg & (pos == p_at) & (q_at < length[ids]) & (q_at <= 3))
    picked |= in_seg & (q_at == 2) & (q_at < length[ids]) & (pos == farther)
    picked |= in_seg & (q_at == 3) & (q_at < length[ids]) & ((pos == s_at) | (pos == e_at))
    # quota >= 4: float64-spaced samples, the one nearest the peak replaced by it.
    qmax = max(max_per_segment, 4)
    offsets = jnp.asarray(_official_offsets(m, qmax))
    big = exists & (quota >= 4) & (quota < length)
    samples = start[:, None] + offsets[jnp.clip(length, 0, m), jnp.clip(quota, 0, qmax)]  # [M, qmax]
    slot_ok = jnp.arange(qmax)[None, :] < quota[:, None]
    has_peak = jnp.any(slot_ok & (samples == peak[:, None]), axis=1)
    dist = jnp.where(slot_ok, jnp.abs(samples - peak[:, None]), _BIG)
    nearest = jnp.argmin(dist, axis=1)  # first minimum = lower i on ties
    replace = (jnp.arange(qmax)[None, :] == nearest[:, None]) & ~has_peak[:, None]
    samples = jnp.where(replace, peak[:, None], samples)
    picked |= _scatter_mask(m, samples, big[:, None] & slot_ok)

    count = jnp.sum(picked)
    trimmed = _top_by_score(cs, picked, k)
    topped = picked | _top_by_score(cs, valid & ~picked, k - count)
    chosen = jnp.where(count >= k, trimmed, topped)
    fallback = _top_by_score(cs, valid, k, later_wins_ties=True)  # no segment, or importance <= 0
    return jnp.where(exists[0] & (total > 0), chosen, fallback)


def _paper_segment_sampling(cs, valid, n_valid, k, threshold_w):
    """bool [M]: Segment Sampling as the paper's equations state it."""
    m = cs.shape[0]
    pos = jnp.arange(m, dtype=jnp.int32)
    nf = jnp.maximum(n_valid, 1).astype(jnp.float32)
    mean = jnp.sum(jnp.where(valid, cs, 0.0)) / nf
    std = jnp.sqrt(jnp.sum(jnp.where(valid, jnp.square(cs - mean), 0.0)) / nf)
    seg, start, end, exists = _segments(cs, valid, mean + np.float32(threshold_w) * std, strict=True)
    best, peak = _segment_stats(cs, seg)
    length = end - start + 1
    total = jnp.sum(jnp.where(exists, best, 0.0))
    raw = jnp.floor(k.astype(jnp.float32) * best / jnp.where(total > 0, total, 1.0)).astype(jnp.int32)
    quota = jnp.where(exists, jnp.clip(raw, 1, length), 0)
    ids = jnp.clip(seg, 0, m - 1)
    in_seg = seg >= 0
    q_at, s_at, p_at, l_at = quota[ids], start[ids], peak[ids], length[ids]
    # The peak, plus quota-1 frames evenly spread over the other L-1 positions: rest
    # index r (0..L-2) is taken if it is the centre of one of quota-1 equal bins.
    rest_idx = jnp.where(pos > p_at, pos - s_at - 1, pos - s_at)
    n_rest = jnp.maximum(q_at - 1, 1)
    bin_of = (rest_idx * n_rest) // jnp.maximum(l_at - 1, 1)
    centre = ((2 * bin_of + 1) * (l_at - 1)) // (2 * n_rest)
    picked = in_seg & ((pos == p_at) | ((q_at > 1) & (pos != p_at) & (rest_idx == centre)))
    count = jnp.sum(picked)
    chosen = jnp.where(count >= k, _top_by_score(cs, picked, k), picked | _top_by_score(cs, valid & ~picked, k - count))
    return jnp.where(exists[0] & (total > 0), chosen, _top_by_score(cs, valid, k))


def select_mask(
    cfg: RetrievalConfig, scores: jax.Array, live: jax.Array, frame_ids: jax.Array, num_history: jax.Array
) -> jax.Array:
    """bool [C]: the slots the current frame attends to.

    Args:
      cfg: static selection settings.
      scores: float32 [C] relevance per slot.
      live: bool [C] slot holds a selectable frame.
      frame_ids: int32 [C] frame number per slot.
      num_history: int32 [] frames streamed before this one.
    """
    if cfg.policy == "full":
        return live
    c = scores.shape[0]
    anchors = live & (frame_ids < cfg.anchor)
    cand = live & (frame_ids >= cfg.anchor)
    # Compact list: candidates in ascending frame order, padded at the end.
    order = jnp.argsort(jnp.where(cand, frame_ids, _BIG), stable=True)
    valid = cand[order]
    cs = jnp.where(valid, scores[order].astype(jnp.float32), -jnp.inf)
    n_valid = jnp.sum(cand).astype(jnp.int32)
    k = jnp.minimum(cfg.top_k, n_valid)
    pos = jnp.arange(c, dtype=jnp.int32)
    if cfg.policy == "topk":
        chosen = _top_by_score(cs, valid, k, later_wins_ties=True)
    elif cfg.policy == "window":
        chosen = valid & (pos >= n_valid - k)
    elif cfg.policy == "uniform":
        # k positions spread evenly over 0..n-1, both ends included (distinct for k <= n).
        i = pos
        spots = (2 * i * (n_valid - 1) + jnp.maximum(k - 1, 1)) // (2 * jnp.maximum(k - 1, 1))
        spots = jnp.where(k == 1, n_valid - 1, spots)
        chosen = _scatter_mask(c, spots, i < k) & valid
    elif cfg.policy == "random":
        key = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), num_history)
        chosen = _top_by_score(jax.random.uniform(key, (c,)), valid, k)
    elif cfg.policy == "segment":
        w = THRESHOLDS[cfg.threshold]
        chosen = jnp.where(n_valid <= k, valid, _official_segment_sampling(cs, valid, n_valid, k, cfg.top_k, w))
    else:  # segment-paper
        w = THRESHOLDS[cfg.threshold]
        chosen = jnp.where(n_valid <= k, valid, _paper_segment_sampling(cs, valid, n_valid, k, w))
    picked = jnp.zeros((c,), bool).at[order].set(chosen)
    # While the history fits the budget, all of it is attended (official gate).
    return jnp.where(num_history <= cfg.budget, live, anchors | picked)


def select_slots(mask: jax.Array, frame_ids: jax.Array, size: int) -> tuple[jax.Array, jax.Array]:
    """Fixed-size gather index of the selected slots, in ascending frame order.

    Returns (slots int32 [size], valid bool [size]); padding entries are masked.
    """
    key = jnp.where(mask, frame_ids, _BIG)
    slots = jnp.argsort(key, stable=True)[:size].astype(jnp.int32)
    return slots, mask[slots]


def select_history(
    cfg: RetrievalConfig, scores: jax.Array, live: jax.Array, frame_ids: jax.Array, num_history: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """The history one frame attends to, as a fixed-size gather index.

    Args: as `select_mask` (scores float32 [C], live bool [C], frame_ids int32 [C],
      num_history int32 []).
    Returns:
      (slots int32 [N], valid bool [N]) in ascending frame order, N = the budget (at
      most C), or C for policy "full" (StreamVGGT: every live slot).
    """
    capacity = scores.shape[0]
    if cfg.policy == "full":
        return select_slots(live, frame_ids, capacity)
    mask = select_mask(cfg, scores, live, frame_ids, num_history)
    return select_slots(mask, frame_ids, min(cfg.budget, capacity))


def relevance(query_desc: jax.Array, key_desc: jax.Array) -> jax.Array:
    """float32 [C]: head-averaged raw dot product of the query descriptor [H, Dh] with
    each slot's key descriptor [C, H, Dh] (no scaling, no softmax)."""
    return jnp.einsum("hd,chd->ch", query_desc, key_desc, precision=jax.lax.Precision.HIGHEST).mean(axis=1)
