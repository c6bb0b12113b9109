"""Revisits read from the retrieval scores (`app.revisits`): constructed score sequences
with known revisits, the loops.json a run writes, and the viewer's lines between the two
cameras of each."""

import json

import numpy as np
import pytest

from rvggt_jax.app.revisits import find_revisits, loops_json


def _sequence(n, revisits, seed=0):
    """n frames retrieving 3 history frames each: frame t the two before it with scores
    around 1 (the neighbours) and one older frame around 0; for (t, j, score) in
    `revisits`, frame t retrieves j at `score`. Each frame's mean and std over its cached
    frames are 0.2 and 0.4 (what the stream reports)."""
    rng = np.random.default_rng(seed)
    selected = np.full((n, 3), -1)
    scores = np.full((n, 3), np.nan)
    for t in range(1, n):
        older = int(rng.integers(0, max(1, t - 2)))
        row = sorted({older, max(0, t - 2), t - 1})
        selected[t, : len(row)] = row
        scores[t, : len(row)] = [rng.normal(0.0, 0.1) if j == older else 1.0 + rng.normal(0, 0.05) for j in row]
    for t, j, s in revisits:
        selected[t, 0], scores[t, 0] = j, s
    mean = np.full(n, 0.2)
    std = np.full(n, 0.4)
    mean[0] = std[0] = np.nan
    return np.arange(n), selected, scores, mean, std


def test_known_revisits_are_found_and_nothing_else():
    """Frames 80 and 95 return to frames 5 and 12 (scores 1.1 and 1.5: 2.25 and 3.25 std
    above the mean); a far match at 0.9 (1.75 std) is no revisit, nor are the high-scoring
    neighbours (within the gap) or the far low-scoring ones."""
    numbers, selected, scores, mean, std = _sequence(120, [(80, 5, 1.1), (95, 12, 1.5), (100, 20, 0.9)])
    found = find_revisits(numbers, selected, scores, mean, std, gap=30, z=2.0)
    assert [(r.frame, r.matched) for r in found] == [(80, 5), (95, 12)]
    assert np.isclose(found[1].z, 3.25) and np.isclose(found[1].score, 1.5)
    assert [(r.frame, r.matched) for r in find_revisits(numbers, selected, scores, mean, std, gap=30, z=1.5)] == [
        (80, 5),
        (95, 12),
        (100, 20),
    ]
    # A gap past both revisits' distance finds neither; a gap of 0 lets the neighbours in.
    assert find_revisits(numbers, selected, scores, mean, std, gap=90, z=2.0) == []
    near = find_revisits(numbers, selected, scores, mean, std, gap=0, z=2.0)
    assert len(near) > 100 and all(r.frame - r.matched >= 1 for r in near)
    record = loops_json(found, 30, 2.0)
    assert record["loops"][0] == {"frame": 80, "matched": 5, "score": 1.1, "z": found[0].z}
    assert "mean + 2 std" in record["rule"]


def test_no_history_or_no_spread_is_no_revisit():
    numbers, selected, scores, mean, std = _sequence(40, [(35, 1, 5.0)])
    std[35] = 0.0  # every cached frame scored alike: nothing stands out
    assert find_revisits(numbers, selected, scores, mean, std, gap=30, z=2.0) == []
    std[35], mean[35] = np.nan, np.nan
    assert find_revisits(numbers, selected, scores, mean, std, gap=30, z=2.0) == []


@pytest.mark.slow
def test_a_run_writes_loops_json_from_its_own_scores(images, weights, tmp_path):
    """loops.json lists exactly the retrieved frames the rule admits, recomputed here
    from retrieval.json and the stream's own score spread (with a gap of 1 on 8 frames)."""
    from rvggt_jax.cli import main

    out = tmp_path / "out"
    assert main(["reconstruct", str(images), *weights, "--loop-gap", "1", "--loop-z", "0.5", "--out", str(out)]) == 0
    loops = json.loads((out / "loops.json").read_text())
    retrieval = json.loads((out / "retrieval.json").read_text())["frames"]
    assert loops["gap"] == 1 and loops["z"] == 0.5 and loops["loops"]
    for loop in loops["loops"]:
        row = next(r for r in retrieval if r["frame"] == loop["frame"])
        assert loop["matched"] in row["selected"] and loop["frame"] - loop["matched"] > 1
        assert np.isclose(loop["score"], row["scores"][row["selected"].index(loop["matched"])])
        assert loop["z"] >= 0.5
    assert json.loads((out / "run.json").read_text())["loops"] == len(loops["loops"])
    # The rule is the one stated: with z = -inf every far retrieved frame is a revisit.
    assert main(["reconstruct", str(images), *weights, "--loop-gap", "1", "--loop-z=-1e9", "--out",
                 str(tmp_path / "all")]) == 0  # fmt: skip
    every = json.loads((tmp_path / "all" / "loops.json").read_text())["loops"]
    far = [(r["frame"], f) for r in retrieval for f in r["selected"] if r["frame"] - f > 1]
    assert sorted((loop["frame"], loop["matched"]) for loop in every) == sorted(far) and far


def test_the_viewer_draws_a_line_between_the_cameras_of_each_revisit():
    import socket

    from rvggt_jax.app import viewer

    frames = [
        viewer.ViewFrame(
            np.zeros((0, 3), np.float32),
            np.zeros((0, 3), np.uint8),
            np.zeros(0, np.float32),
            np.hstack([np.eye(3), [[float(i)], [0], [0]]]),
            1.0,
            1.25,
            None,
            number=10 + i,
        )  # fmt: skip
        for i in range(5)
    ]
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    scene = viewer.Scene(frames, port=port)
    try:
        drawn, add_lines = [], scene.server.scene.add_line_segments
        scene.server.scene.add_line_segments = lambda name, **kw: (drawn.append((name, kw["points"])),
                                                                   add_lines(name, **kw))  # fmt: skip
        assert scene.show_loops([(4, 0), (3, 1)]) == 2
        name, points = drawn[-1]
        assert name == "/loops" and points.shape == (2, 2, 3)
        np.testing.assert_allclose(points[0], [[4, 0, 0], [0, 0, 0]])
    finally:
        scene.close()


def test_the_viewer_reads_loops_json_by_frame_number(tmp_path):
    from rvggt_jax.app.viewer import load_loops

    (tmp_path / "loops.json").write_text(
        json.dumps({"loops": [{"frame": 12, "matched": 10}, {"frame": 14, "matched": 2}]})  # 2: a map's frame
    )
    assert load_loops(tmp_path, [10, 11, 12, 13, 14]) == [(2, 0)]
    assert load_loops(tmp_path / "missing", [10]) == []
