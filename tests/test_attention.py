"""History-attention backends: each one matches the official fixtures (with every
selection exact) and ignores padded and empty slots bit for bit; no silent fallback.
The reference backend ("xla", the default) is covered by test_parity_stream.py and
test_retrieval.py; here the others run the same checks."""

import json

import numpy as np
import pytest

import rvggt_jax
from rvggt_jax.nn.history_attention import BACKENDS, resolve_backend
from rvggt_jax.parity import max_relative_error
from rvggt_jax.retrieval import RetrievalConfig
from rvggt_jax.state import init_state
from rvggt_jax.stream import PREDICTIONS
from rvggt_jax.testing import random_frames

OTHERS = tuple(b for b in BACKENDS if b != "xla")


@pytest.mark.parametrize("backend", OTHERS)
@pytest.mark.parametrize(
    "fixture, retrieval",
    [
        ("tiny_stream_full.npz", RetrievalConfig(policy="full")),
        ("tiny_stream_retrieve.npz", RetrievalConfig(policy="segment", top_k=4, anchor=1)),
    ],
)
def test_backend_matches_the_official_streams(backend, fixture, retrieval, reference_dir, tiny_cfg, tiny_params):
    ref = np.load(reference_dir / fixture)
    options = rvggt_jax.StreamOptions(retrieval=retrieval, attention=backend)
    # Spare slots: in full mode the empty ones must cost and change nothing.
    _, out = rvggt_jax.stream(
        tiny_params, ref["frames"].transpose(0, 2, 3, 1), cfg=tiny_cfg, options=options, capacity=len(ref["frames"]) + 3
    )
    for name in PREDICTIONS:
        assert max_relative_error(out[name], ref[name]) < 1e-4, (backend, name)
    if retrieval.policy == "segment":
        record = json.loads((reference_dir / "tiny_stream_retrieve_selection.json").read_text())
        rows = [[int(f) for f in row if f >= 0] for row in np.asarray(out.selected)[1:]]
        assert rows == record["selected_history_indices_per_frame_from_frame_1"]


@pytest.mark.parametrize("backend", OTHERS)
def test_masked_and_empty_slots_change_nothing(backend, small_model):
    cfg, params = small_model
    options = rvggt_jax.StreamOptions(retrieval=RetrievalConfig(top_k=2, anchor=1), attention=backend)
    frames = random_frames(5, 28, 28)
    state = init_state(cfg, (28, 28), 7)
    _, clean = rvggt_jax.stream(params, frames, cfg=cfg, options=options, state=state)
    noisy = state.replace(k=state.k + 100.0, v=state.v - 50.0, cam_k=state.cam_k + 9.0, key_desc=state.key_desc + 3.0)
    _, out = rvggt_jax.stream(params, frames, cfg=cfg, options=options, state=noisy)
    for k in PREDICTIONS:
        np.testing.assert_array_equal(np.asarray(out[k]), np.asarray(clean[k]), err_msg=f"{backend} {k}")


def test_backend_names_are_checked_not_replaced():
    assert resolve_backend("auto", "cpu") in BACKENDS and resolve_backend("auto", "gpu") in BACKENDS
    assert [resolve_backend(b) for b in BACKENDS] == list(BACKENDS)
    with pytest.raises(ValueError, match="attention"):
        resolve_backend("cudnn")
    with pytest.raises(ValueError, match="attention"):
        rvggt_jax.StreamOptions(attention="flash")
