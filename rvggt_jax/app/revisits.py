"""Revisits (loop-closure candidates) read from the retrieval the stream already did.

A frame t revisits a history frame j when the stream retrieved j for t, j lies more than
`gap` frames back (t - j > gap), and j's relevance to t stands out of t's scores over
every frame cached when t was streamed: score >= mean + z * std of those scores (the
mean and std come out of the stream with each frame: `FrameOutputs.score_mean/std`).
The scores are the retrieval's own (head-averaged dot products of mean-pooled query and
key descriptors at the first global layer), so this costs nothing on the device. It is a
signal for loop closure, not a correction: no pose graph is solved here.
"""

import dataclasses

import numpy as np

from rvggt_jax.config import DEFAULT_LOOP_GAP, DEFAULT_LOOP_Z


@dataclasses.dataclass(frozen=True)
class Revisit:
    """frame: the frame that revisits; matched: the earlier frame it retrieved; score: the
    relevance; z: (score - mean) / std over the frame's cached frames."""

    frame: int
    matched: int
    score: float
    z: float


def find_revisits(
    numbers: np.ndarray,
    selected: np.ndarray,
    scores: np.ndarray,
    score_mean: np.ndarray,
    score_std: np.ndarray,
    gap: int = DEFAULT_LOOP_GAP,
    z: float = DEFAULT_LOOP_Z,
) -> list[Revisit]:
    """The revisits of n streamed frames, in frame order (then by score, highest first).

    Args:
      numbers: int [n] the frames' numbers in the stream.
      selected: int [n, N] the history frame numbers each retrieved (-1 padded).
      scores: float [n, N] their relevance (NaN padded).
      score_mean, score_std: float [n] each frame's relevance over every cached frame
        (NaN for a frame with no history).
      gap: frames back a match must lie beyond; z: standard deviations above the mean.
    """
    found = []
    for t, row, row_scores, mean, std in zip(numbers, selected, scores, score_mean, score_std):
        if not (np.isfinite(mean) and np.isfinite(std)) or std <= 0:
            continue
        for j, s in zip(row, row_scores):
            if j >= 0 and t - j > gap and np.isfinite(s) and s >= mean + z * std:
                found.append(Revisit(int(t), int(j), float(s), float((s - mean) / std)))
    return sorted(found, key=lambda r: (r.frame, -r.score))


def loops_json(revisits: list[Revisit], gap: int, z: float) -> dict:
    """loops.json: the rule and the revisits."""
    return {
        "rule": f"retrieved frame more than {gap} frames back with relevance >= mean + {z:g} std of the frame's "
        "relevance over every cached frame",
        "gap": gap,
        "z": z,
        "loops": [dataclasses.asdict(r) for r in revisits],
    }
