"""Evaluation metrics: the official values on synthetic inputs, and cases with answers
known analytically."""

import json

import numpy as np
import pytest

from rvggt_jax.eval.depth_metrics import depth_metrics, pooled
from rvggt_jax.eval.pose_metrics import pose_metrics, trajectory_metrics, tum_rows, umeyama_sim3
from rvggt_jax.eval.recon_metrics import icp_point_to_point, lower_nanmedian, reconstruction_metrics
from rvggt_jax.parity import check_metrics


@pytest.fixture(scope="module")
def official_rows(reference_dir):
    """The metric checks on the official fixtures, computed once for this module."""
    inputs = dict(np.load(reference_dir / "metrics_inputs.npz"))
    expected = json.loads((reference_dir / "metrics_expected.json").read_text())
    return check_metrics(inputs, expected)


@pytest.mark.slow
def test_official_metric_values(official_rows):
    rows = official_rows
    assert len(rows) == 3 * 9 + 3 * 9 + 2 * 3
    bad = [r for r in rows if not r[3]]
    assert not bad, bad
    # The float32-resolution fallback is used for exactly one value, the Log RMSE of
    # a perfect prediction (3.9e-8), and nowhere else.
    assert [r[0] for r in rows if "eps" in r[4]] == ["depth0.Log RMSE"]


def test_metrics_command(reference_dir, capsys, monkeypatch):
    """The command's plumbing (files, report, exit code) on rows of the checker's shape (the
    official values themselves are test_official_metric_values': computing them is slow)."""
    from rvggt_jax import parity

    rows = [(f"metric{i}", 1.0, 1.0, True, "rel <= 1e-06") for i in range(60)]
    files = ["--inputs", str(reference_dir / "metrics_inputs.npz")]
    files += ["--expected", str(reference_dir / "metrics_expected.json")]
    monkeypatch.setattr(parity, "check_metrics", lambda inputs, expected: rows)
    assert parity.main(["metrics", *files]) == 0 and "60 passed, 0 failed" in capsys.readouterr().out
    rows[7] = ("depth1.AbsRel", 0.5, 0.25, False, "rel <= 1e-06")
    assert parity.main(["metrics", *files]) == 1
    printed = capsys.readouterr().out
    assert "depth1.AbsRel" in printed and "FAIL" in printed and "59 passed, 1 failed" in printed


def _plane_scene(t=2, h=240, w=248):
    """GT points on a wavy surface seen by an identity camera."""
    v, u = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    x, y = (u - w / 2) / 200.0, (v - h / 2) / 200.0
    z = 2.0 + 0.2 * np.sin(3 * x) * np.cos(2 * y)
    pts = np.stack([x * z, y * z, z], -1).astype(np.float32)
    return np.stack([np.eye(4, dtype=np.float32)] * t), np.stack([pts] * t), np.ones((t, h, w), bool)


def test_recon_perfect_and_scaled_predictions_score_zero():
    c2w, gt, valid = _plane_scene()
    # A prediction off by a scale and a depth shift is aligned away exactly.
    pred = gt * 3.0
    pred[..., 2] += 0.7
    m = reconstruction_metrics(c2w, gt, valid, pred)
    assert m["acc"] < 1e-5 and m["comp"] < 1e-5 and m["nc"] > 0.999


def test_icp_recovers_a_known_rigid_offset():
    rng = np.random.default_rng(0)
    target = rng.uniform(-1, 1, (3000, 3))
    a = 0.02
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    source = (target - np.array([0.01, -0.02, 0.015])) @ rot  # source = R^T (target - t)
    trans, fitness, rmse = icp_point_to_point(source, target, threshold=0.1)
    np.testing.assert_allclose(trans[:3, :3], rot, atol=1e-6)
    assert fitness == 1.0 and rmse < 1e-8


def test_lower_median_matches_torch_nanmedian():
    assert lower_nanmedian(np.array([4.0, 1.0, np.nan, 3.0, 2.0])) == 2.0  # lower of (2, 3)
    assert lower_nanmedian(np.array([5.0, np.nan, 1.0])) == 1.0


def test_depth_scale_alignment_recovers_a_known_scale():
    rng = np.random.default_rng(0)
    gt = rng.uniform(0.5, 8.0, (3, 16, 16))
    gt[0, 0, :4] = 75.0  # beyond the 70 m cap: not counted
    gt[1, 1, :3] = -1.0  # invalid
    m = depth_metrics(gt / 2.5, gt, max_depth=70, align="scale")
    assert m["valid_pixels"] == 3 * 256 - 7
    assert m["Abs Rel"] < 1e-6 and m["δ < 1.25"] == 1.0
    raw = depth_metrics(gt / 2.5, gt, align="metric")
    assert raw["Abs Rel"] == pytest.approx(0.6, rel=1e-5)  # |x/2.5 - x| / x


def test_depth_scale_and_shift_alignment_improves_on_scale_only():
    rng = np.random.default_rng(1)
    gt = rng.uniform(1.0, 5.0, (2, 20, 20))
    pred = 0.5 * gt + 0.08
    shifted = depth_metrics(pred, gt, align="scale&shift")
    scaled = depth_metrics(pred, gt, align="scale")
    assert shifted["Abs Rel"] < scaled["Abs Rel"]


def test_pooled_depth_average_weights_by_valid_pixels():
    a = {"Abs Rel": 0.1, "valid_pixels": 100.0} | {
        k: 0.0 for k in ("Sq Rel", "RMSE", "Log RMSE", "δ < 1.", "δ < 1.25", "δ < 1.25^2", "δ < 1.25^3")
    }
    b = dict(a, **{"Abs Rel": 0.4, "valid_pixels": 300.0})
    assert pooled([a, b])["Abs Rel"] == pytest.approx(0.325)


def _curve(n=20):
    s = np.linspace(0, 1, n)
    return np.stack([s, np.sin(3 * s), 0.5 * s * s], -1)


def test_umeyama_recovers_a_known_sim3():
    x = _curve()
    a = 0.7
    rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    y = 2.5 * x @ rot.T + np.array([1.0, -2.0, 0.3])
    r, t, s = umeyama_sim3(x, y)
    np.testing.assert_allclose(r, rot, atol=1e-10)
    assert s == pytest.approx(2.5) and np.allclose(t, [1.0, -2.0, 0.3])


def test_trajectory_errors_of_known_trajectories():
    pos = _curve()
    gt = np.tile(np.eye(4), (len(pos), 1, 1))
    gt[:, :3, 3] = pos
    # A Sim(3) copy of the GT has zero error.
    sim = gt.copy()
    sim[:, :3, 3] = 0.4 * pos + 1.0
    m = trajectory_metrics(tum_rows(sim), tum_rows(gt))
    assert m["ate"] < 1e-10 and m["rpe_trans"] < 1e-10 and m["rpe_rot"] < 1e-6
    # An extra rotation of theta per frame gives RPE-rot = theta exactly.
    theta = np.radians(2.0)
    drift = gt.copy()
    for i in range(len(pos)):
        c, s = np.cos(i * theta), np.sin(i * theta)
        drift[i, :3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    m = trajectory_metrics(tum_rows(drift), tum_rows(gt))
    assert m["rpe_rot"] == pytest.approx(2.0, rel=1e-9) and m["ate"] < 1e-10


def test_pose_readings_official_and_corrected():
    # Identity rotations with w2c translations t: the official reading takes t as the
    # position, the corrected one the camera centre -t.
    n = 12
    pos = _curve(n)
    enc = np.zeros((n, 9), np.float32)
    enc[:, :3] = -pos
    enc[:, 6] = 1.0
    enc[:, 7:] = 1.0
    gt = np.tile(np.eye(4), (n, 1, 1))
    gt[:, :3, 3] = pos
    corrected = pose_metrics(enc, gt, reading="corrected")
    assert corrected["ate"] < 1e-6
    official = pose_metrics(enc, gt, reading="official")
    np.testing.assert_allclose(np.asarray(official["pred_tum"])[:, :3], -pos, atol=1e-6)
    # -pos is a point reflection of the GT, which no Sim(3) produces: the official
    # reading leaves an error the corrected one does not.
    assert official["ate"] > 1e-3 > 1e3 * corrected["ate"]
