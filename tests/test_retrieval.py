"""RetrieveVGGT selection: official cases, retrieval stream parity, on-device scan."""

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rvggt_jax
from rvggt_jax.parity import REORDERED, max_relative_error
from rvggt_jax.retrieval import RetrievalConfig, select_mask
from rvggt_jax.state import init_state
from rvggt_jax.stream import PREDICTIONS, _scan, own_copy, resolve_options
from rvggt_jax.testing import SMALL_CAPACITY, SMALL_CHUNK, SMALL_HW, random_frames, small_options

RETRIEVE = RetrievalConfig(policy="segment", top_k=4, anchor=1, threshold="mean+0.3std")


@pytest.mark.slow
def test_official_selection_cases_exact(reference_dir, capsys):
    """All 586 official selections, exactly, through the parity command (its output names
    the first failing cases: setting, got, want)."""
    from rvggt_jax.parity import main

    lines = (reference_dir / "selection_cases.jsonl").read_text().splitlines()
    assert len(lines) == 586
    code = main(["selection", "--cases", str(reference_dir / "selection_cases.jsonl")])
    printed = capsys.readouterr().out
    assert code == 0 and printed.splitlines()[-1] == "586 passed, 0 failed", printed


def test_selection_command_fails_on_wrong_answer(reference_dir, tmp_path, capsys):
    from rvggt_jax.parity import main

    case = json.loads((reference_dir / "selection_cases.jsonl").read_text().splitlines()[0])
    case["selected"] = case["selected"][:-1]
    bad = tmp_path / "bad.jsonl"
    bad.write_text(json.dumps(case) + "\n")
    assert main(["selection", "--cases", str(bad)]) == 1
    assert "0 passed, 1 failed" in capsys.readouterr().out


def _primitives(jaxpr, seen):
    for eqn in jaxpr.eqns:
        seen.add(eqn.primitive.name)
        for v in eqn.params.values():
            for sub in v if isinstance(v, (list, tuple)) else [v]:
                if hasattr(sub, "jaxpr"):
                    _primitives(sub.jaxpr if hasattr(sub.jaxpr, "eqns") else sub.jaxpr.jaxpr, seen)
                elif hasattr(sub, "eqns"):
                    _primitives(sub, seen)
    return seen


@pytest.mark.slow
def test_whole_stream_is_one_scan_without_host_round_trips(small_model):
    cfg, params = small_model
    options = resolve_options(small_options(), cfg, SMALL_HW, SMALL_CAPACITY)  # the canonical stream's program
    frames, real = jnp.asarray(random_frames(SMALL_CHUNK, *SMALL_HW)), jnp.ones(SMALL_CHUNK, bool)
    state = init_state(cfg, SMALL_HW, SMALL_CAPACITY)
    closed = jax.make_jaxpr(lambda p, s, f, r: _scan(p, s, f, cfg, options, r))(params, state, frames, real)
    prims = _primitives(closed.jaxpr, set())
    assert "scan" in prims
    assert not [p for p in prims if "callback" in p or "feed" in p], prims
    # And at run time: no device-to-host transfer once inputs are on the device.
    _scan(params, own_copy(state), frames, cfg, options, real)  # compile outside the guard (the scan takes its state)
    state = own_copy(state)
    with jax.transfer_guard("disallow"):
        new_state, out = _scan(params, state, frames, cfg, options, real)
        jax.block_until_ready(out)
    assert np.asarray(out["selected"]).shape == (SMALL_CHUNK, 3)


@pytest.mark.slow
def test_budget_reached_only_after_history_exceeds_it(small_model):
    """A budget of 3 (anchor 1 + top-k 2) in 8 unbounded slots, chunks of 4 (the program of
    test_driver's overflow test), against the same stream with policy "full"."""
    from rvggt_jax.driver import Chunking, stream_all

    cfg, params = small_model
    frames = random_frames(2 * SMALL_CHUNK, *SMALL_HW)
    stream = functools.partial(stream_all, params, frames, cfg=cfg, capacity=8, chunking=Chunking(chunk=SMALL_CHUNK))
    _, seg = stream(options=small_options(bounded=False))
    _, full = stream(options=small_options(bounded=False, retrieval=RetrievalConfig(policy="full", top_k=2, anchor=1)))
    # Frames 0..3 have at most anchor + top_k = 3 history frames: the same as full (up
    # to summation order: the gather widths differ).
    for k in PREDICTIONS:
        assert max_relative_error(seg[k][:4], full[k][:4]) < REORDERED, k
        assert not np.allclose(np.asarray(seg[k][4:]), np.asarray(full[k][4:]))
    sel = np.asarray(seg["selected"])
    assert sel.shape == (8, 3)
    assert ((sel[4:] >= 0).sum(axis=1) == 3).all() and (sel[4:, 0] == 0).all()  # anchor kept


# Jitted (a program a policy): op by op, each policy compiled dozens of small programs.
_select_mask = jax.jit(select_mask, static_argnums=0)


def _mask(cfg, scores, n_hist=None, deleted=()):
    n = len(scores)
    live = np.ones(n, bool)
    live[list(deleted)] = False
    return np.nonzero(
        np.asarray(
            _select_mask(
                cfg,
                jnp.asarray(scores, jnp.float32),
                jnp.asarray(live),
                jnp.arange(n, dtype=jnp.int32),
                jnp.int32(n if n_hist is None else n_hist),
            )
        )
    )[0].tolist()


def test_baseline_policies():
    scores = np.sin(np.arange(20) / 2.0)
    assert _mask(RetrievalConfig(policy="window", top_k=4, anchor=1), scores) == [0, 16, 17, 18, 19]
    assert _mask(RetrievalConfig(policy="uniform", top_k=4, anchor=1), scores) == [0, 1, 7, 13, 19]
    assert _mask(RetrievalConfig(policy="topk", top_k=3, anchor=1), scores) == [0] + sorted(
        (np.argsort(-scores[1:])[:3] + 1).tolist()
    )
    assert _mask(RetrievalConfig(policy="full"), scores) == list(range(20))
    r1 = _mask(RetrievalConfig(policy="random", top_k=5, seed=1), scores)
    assert r1 == _mask(RetrievalConfig(policy="random", top_k=5, seed=1), scores) and len(r1) == 6
    assert r1 != _mask(RetrievalConfig(policy="random", top_k=5, seed=2), scores)
    # Tombstoned frames are never selected and the anchor stays.
    got = _mask(RetrievalConfig(policy="window", top_k=4, anchor=1), scores, deleted=(18, 19))
    assert got == [0, 14, 15, 16, 17]


@pytest.mark.slow
def test_policies_select_the_same_op_by_op_as_jitted():
    """Every policy's selection outside jit (op by op, as a caller without jit runs it)
    equals the jitted one the tests here and the stream use: logic that read concrete
    values would differ."""
    n = 20
    scores = jnp.asarray(np.sin(np.arange(n) / 2.0), jnp.float32)
    live = jnp.asarray(np.arange(n) != 17)
    args = (scores, live, jnp.arange(n, dtype=jnp.int32), jnp.int32(n))
    for policy in ("segment", "segment-paper", "window", "uniform", "topk", "random", "full"):
        cfg = RetrievalConfig(policy=policy, top_k=4, anchor=1)
        np.testing.assert_array_equal(np.asarray(select_mask(cfg, *args)), np.asarray(_select_mask(cfg, *args)), policy)


@pytest.mark.slow
def test_segment_paper_variant():
    # Two bumps: the paper's variant takes each bump's peak and fills by score.
    scores = np.full(30, -1.0)
    scores[5:9] = [1, 3, 2, 1]
    scores[20:23] = [2, 5, 2]
    cfg = RetrievalConfig(policy="segment-paper", top_k=4, anchor=1, threshold="mean")
    got = _mask(cfg, scores)
    assert 0 in got and 6 in got and 21 in got and len(got) == 5
    assert set(got) - {0} <= set(range(5, 9)) | set(range(20, 23))


def test_defaults_follow_the_paper():
    r = rvggt_jax.StreamOptions().retrieval
    assert (r.policy, r.anchor, r.top_k, r.budget, r.threshold) == ("segment", 1, 47, 48, "mean+0.3std")
    with pytest.raises(ValueError, match="policy"):
        RetrievalConfig(policy="nearest")
    with pytest.raises(ValueError, match="top_k"):
        RetrievalConfig(top_k=0)
