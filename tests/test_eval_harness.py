"""The evaluation harness end to end on a synthetic scene with exact ground truth."""

import json
from pathlib import Path

import numpy as np
import pytest

from rvggt_jax.eval import datasets, synthetic
from rvggt_jax.eval.recon_metrics import reconstruction_metrics

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    synthetic.write_7scenes(root / "7scenes", n=10)  # every 2nd frame: 5
    synthetic.write_bonn(root / "bonn", n=4)
    synthetic.write_tum(root / "tum", n=6)
    return root


def test_loaders_apply_the_official_preprocessing(scene):
    seq = datasets.seven_scenes(scene / "7scenes", max_frames=3)[0]
    frame = seq.load(0)
    assert seq.num_frames == 3 and frame["image"].shape == (392, 518, 3)
    # The protocol's resulting intrinsics for 640x480 7-Scenes frames (section 1.2).
    np.testing.assert_allclose(frame["intrinsics"][[0, 0, 1], [0, 2, 2]], [428.75, 258.908, 195.908], atol=1e-3)
    # Unprojected GT points lie on the synthetic room's walls.
    p = frame["pts3d"][frame["valid"]]
    walls = np.min(np.abs(np.concatenate([p - synthetic.ROOM_MIN, p - synthetic.ROOM_MAX], 1)), 1)
    assert np.mean(walls < 0.02) > 0.99
    assert datasets.bonn(scene / "bonn", max_frames=4)[0].load(0)["image"].shape == (378, 518, 3)
    tum = datasets.tum_dynamics(scene / "tum", max_frames=6)[0]
    assert tum.num_frames == 6 and tum.load(0)["image"].shape == (392, 518, 3)
    np.testing.assert_allclose(tum.load(3)["c2w"], synthetic.camera_path(6)[3], atol=1e-6)


@pytest.mark.slow
def test_ground_truth_as_prediction_scores_perfectly(scene):
    """The harness plumbing (alignment, crop, ICP, metrics) on a prediction = the GT."""
    seq = datasets.seven_scenes(scene / "7scenes", max_frames=3)[0]
    frames = list(seq)
    c2w = np.stack([f["c2w"] for f in frames])
    gt = np.stack([f["pts3d"] for f in frames])
    # The model predicts in the first camera's frame.
    w2c0 = np.linalg.inv(c2w[0])
    pred = gt @ w2c0[:3, :3].T + w2c0[:3, 3]
    m = reconstruction_metrics(c2w, gt, np.stack([f["valid"] for f in frames]), pred)
    assert m["acc"] < 1e-4 and m["comp"] < 1e-4 and m["nc"] > 0.99


def test_wrong_root_names_the_expected_layout(tmp_path):
    with pytest.raises(datasets.DatasetError, match="TestSplit.txt"):
        datasets.seven_scenes(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(datasets.DatasetError, match="rgb_N"):
        datasets.bonn(tmp_path / "empty")
    with pytest.raises(datasets.DatasetError, match="groundtruth"):
        datasets.tum_dynamics(tmp_path / "empty")


def _script(name, *args):
    """`python -m experiments.NAME ARGS`, in this process (its `main` is what the command
    runs; eval_pose runs in real processes of its own in test_processes.py)."""
    import importlib

    importlib.import_module(f"experiments.{name}").main([*map(str, args)])


@pytest.mark.slow
def test_eval_scripts_run_end_to_end(scene, reference_dir, tmp_path):
    w = ["--weights", reference_dir / "tiny_checkpoint.safetensors", "--config", reference_dir / "tiny_config.json"]
    # 5 frames at 56x70, top-k 2, "blocked": the stream program of the evaluation grid in
    # test_processes.py (its own frames, the same compiled program).
    grid = ["--frames", "5", "--top-k", "2", "--size", "56x70", "--attention", "blocked"]
    _script("eval_recon", "--dataset", "7scenes", "--root", scene / "7scenes", *w, *grid, "--out", tmp_path / "recon")
    depth = ["--dataset", "bonn", "--root", scene / "bonn", *w, "--frames", "4", "--top-k", "2", "--size", "70"]
    _script("eval_depth", *depth, "--out", tmp_path / "depth")
    recon = json.loads((tmp_path / "recon/results.json").read_text())["results"]
    assert set(recon) == {"segment"}  # several policies in one grid: test_processes.py
    assert np.isfinite(recon["segment"]["5"]["mean"]["acc"])
    depth = json.loads((tmp_path / "depth/results.json").read_text())["results"]["segment"]["4"]["mean"]
    assert 0 <= depth["δ < 1.25"] <= 1 and depth["valid_pixels"] == 4 * 480 * 640
    # eval_pose runs in test_processes.py (alone and over two processes).


def test_eval_options_keep_the_pose_reading():
    """Bug: the evaluation's options dropped --pose-reading (always "reference")."""
    from rvggt_jax.arguments import stream_options
    from rvggt_jax.eval.harness import parser

    ap = parser("x", ("tum",), [6], "518", "width")
    args = ap.parse_args(
        [
            "--dataset",
            "tum",
            "--root",
            "r",
            "--weights",
            "random",
            "--out",
            "o",
            "--pose-reading",
            "camera",
            "--pose-aware",
            "--policy",
            "window",
            "segment",
        ]
    )
    options = stream_options(args, "segment")
    assert options.spatial.pose_reading == "camera" and options.spatial.pose_aware
    assert options.retrieval.policy == "segment" and not options.bounded
