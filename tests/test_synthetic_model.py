"""The model trained here and shipped in the package (`--weights synthetic`): it loads, it
is the `synthetic` preset, and it still reaches its model card's depth and pose scores on
two of the card's validation seeds, in process and through `rvggt reconstruct`'s own
exports (depth PNGs and cameras.json), so a change that breaks the model is caught."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

import rvggt_jax
from rvggt_jax import checkpoint
from rvggt_jax.cli import main
from rvggt_jax.data import scenes
from rvggt_jax.presets import PRESETS
from rvggt_jax.training import validate

WEIGHTS = Path(rvggt_jax.__file__).parent / "weights"
CARD = json.loads((WEIGHTS / "synthetic_metrics.json").read_text())
SEEDS = [int(s) for s in list(CARD["seeds"])[:2]]
# Other machines sum in other orders: a few thousandths, never a broken model's tenths.
ABS_TOLERANCE = {"abs_rel": 0.01, "delta_1_25": 0.01, "ate": 0.02, "rpe_trans": 0.02, "rpe_rot_deg": 0.5}


@pytest.fixture(scope="module")
def model():
    return rvggt_jax.load(checkpoint.resolve("synthetic"))


def _close_to_card(scores: dict, seed: int) -> None:
    card = CARD["seeds"][str(seed)]
    for key, tol in ABS_TOLERANCE.items():
        assert abs(scores[key] - card[key]) <= tol, (seed, key, scores[key], card[key])


def test_the_shipped_file_is_the_synthetic_preset_and_small(model):
    cfg, params = model
    assert cfg == PRESETS["synthetic"][0]
    assert (WEIGHTS / "synthetic.safetensors").stat().st_size <= 10_000_000
    assert (WEIGHTS / "MODEL_CARD.md").read_text().count("Not the official StreamVGGT model") == 1
    assert checkpoint.native_width("synthetic") == 112


@pytest.mark.slow
def test_it_reaches_its_cards_scores_on_two_validation_seeds(model):
    cfg, params = model
    options = validate.stream_options(**CARD["options"])
    for seed in SEEDS:
        scores = validate.score_loop(params, cfg, tuple(CARD["size"]), validate.LoopSpec(seed), options)
        _close_to_card(scores, seed)


def _read_exports(out: Path) -> tuple[np.ndarray, np.ndarray]:
    """depth [S, H, W] from depth/*.png (millimetres) and c2w [S, 3, 4] from cameras.json."""
    names = sorted(p for p in (out / "depth").glob("*.png"))
    depth = np.stack([cv2.imread(str(p), cv2.IMREAD_UNCHANGED).astype(np.float64) / 1000.0 for p in names])
    frames = json.loads((out / "cameras.json").read_text())["frames"]
    c2w = np.stack([np.asarray(f["c2w"], np.float64)[:3] for f in sorted(frames, key=lambda f: f["frame"])])
    return depth, c2w


@pytest.mark.slow
def test_rvggt_reconstruct_exports_carry_the_same_geometry(tmp_path):
    """The user's path: rendered frames in a folder, `rvggt reconstruct --weights synthetic`,
    scored from its files alone as the held-out checks score them."""
    seed = SEEDS[0]
    spec = validate.LoopSpec(seed)
    seq = scenes.sequence(spec.seed, spec.frames, tuple(CARD["size"]), path=spec.path, laps=spec.laps)
    scenes.write_frames(seq, tmp_path / "frames")
    out = tmp_path / "out"
    args = ["reconstruct", str(tmp_path / "frames"), "--weights", "synthetic", "--out", str(out)]
    assert main([*args, "--policy", CARD["options"]["policy"], "--top-k", str(CARD["options"]["top_k"])]) == 0
    depth, c2w = _read_exports(out)
    assert depth.shape == seq.depth.shape
    scores = {**validate.depth_scores(depth, seq.depth), **validate.pose_scores(c2w, seq.c2w)}
    _close_to_card(scores, seed)


@pytest.mark.slow
def test_it_reads_its_input_rather_than_drawing_the_average_room():
    """The failure a card's scores alone hid (BENCHMARKS.md, "The trained model"): a model
    that draws one depth map and one pose for every frame scores about as well as the
    mean map on these rooms. The shipped one must beat its own mean map (what it would
    score if it ignored its input) and vary its maps and cameras over frames as the
    truth does, on 8-frame clips of the card's validation rooms: the card's verdict
    (`validate.reads_its_input` of its diagnosis), measured again."""
    from experiments.diagnose_model import diagnose

    d = diagnose("synthetic", frames=8)
    assert validate.reads_its_input(d), d  # beats its mean map by 5 %; spreads over a quarter of the truth's
    for key in ("depth_abs_rel", "mean_map_abs_rel", "depth_spread_ratio", "translation_spread_ratio"):
        assert abs(d[key] - CARD["diagnosis"][key]) <= 0.01, (key, d[key], CARD["diagnosis"][key])


def test_the_token_probe_finds_a_linear_signal_and_no_signal_in_noise():
    """`pose_reading`'s probe says "the token holds no turn" (BENCHMARKS.md, "Why its pose is
    poor"); that verdict is only worth something if the probe finds a turn that is there.
    Features of 256 dims over rooms: a target that is a noisy linear read of them scores
    near 1 on the held-out rooms, one independent of them near 0."""
    from experiments.diagnose_model import _ridge_held_out_corr

    rng = np.random.default_rng(0)
    x = rng.normal(size=(1600, 256))
    held_out = np.arange(1600) % 4 == 3
    signal = x @ rng.normal(size=256) + rng.normal(scale=2.0, size=1600)
    assert _ridge_held_out_corr(x, signal, held_out) > 0.9
    assert abs(_ridge_held_out_corr(x, rng.normal(size=1600), held_out)) < 0.15


def test_the_point_map_yaw_is_the_turn_a_true_point_map_implies():
    """`pose_reading`'s corr_yaw_points reads the turn a point map implies: on a point map
    made from a depth map and a known camera (20 degrees of yaw, a shift, a scale), the
    fit gives that rotation back and `_yaw_deg` its 20 degrees."""
    from experiments.diagnose_model import _points_rotation, _yaw_deg

    h, w = 12, 16
    k = np.array([[14.0, 0, w / 2], [0, 14.0, h / 2], [0, 0, 1]])
    depth = 2.0 + np.add.outer(np.linspace(0, 1, h), np.linspace(0, 0.5, w))  # a tilted plane
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    cam = np.stack([(u - k[0, 2]) / k[0, 0] * depth, (v - k[1, 2]) / k[1, 1] * depth, depth], -1)
    a = np.radians(20.0)
    rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    world = 0.7 * cam @ rot.T + np.array([0.3, -0.1, 0.5])
    np.testing.assert_allclose(_points_rotation(depth, world, k), rot, atol=1e-9)
    assert abs(_yaw_deg(rot) - 20.0) < 1e-9
