"""Streams one evaluation sequence through the model and keeps what the metrics need."""

import numpy as np

import rvggt_jax
from rvggt_jax.state import init_state


def stream_sequence(params, cfg, options, sequence, capacity=None, chunk=16,
                    keep=("pose_enc", "depth", "world_points")):
    """Runs the jitted scan over a sequence in chunks.

    Args:
      sequence: a `datasets.Sequence`.
      capacity: history slots (default: the sequence length, i.e. nothing is evicted,
        as the official runs keep every frame).
      keep: model outputs to return.
    Returns:
      (outputs {name: [T, ...]} NumPy, ground truth list of per-frame dicts without
      the image, selected [T, N] history frame numbers).
    """
    outputs = {k: [] for k in keep}
    selected, truth, batch, state = [], [], [], None

    def flush():
        nonlocal state, batch
        images = np.stack(batch)
        if state is None:
            state = init_state(cfg, images.shape[1:3], capacity or sequence.num_frames, np.dtype(options.dtype))
        state, out = rvggt_jax.stream(params, images, cfg=cfg, options=options, state=state)
        for k in keep:
            outputs[k].append(np.asarray(out[k]))
        selected.append(np.asarray(out["selected"]))
        batch = []

    for frame in sequence:
        batch.append(frame.pop("image"))
        truth.append(frame)
        if len(batch) == chunk:
            flush()
    if batch:
        flush()
    return {k: np.concatenate(v) for k, v in outputs.items()}, truth, np.concatenate(selected)
