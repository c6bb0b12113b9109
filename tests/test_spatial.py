"""Pose-aware spatial memory: the official trace, pose readings, robustness."""

import json

import jax
import jax.numpy as jnp
import numpy as np

from rvggt_jax.parity import check_spatial_trace, main
from rvggt_jax.spatial import NO_CELL, SpatialConfig, init_memory, read_pose, record_pose


def test_official_trace_reproduced_exactly(reference_dir):
    trace = json.loads((reference_dir / "spatial_memory_trace.json").read_text())
    results = check_spatial_trace(trace)
    assert len(results) == 13
    assert all(not problems for _, problems in results), [r for r in results if r[1]]
    # The trace really exercises compression (tombstones appear at 200 and 400).
    assert len(trace["trace"][-1]["deleted"]) > 100


def test_spatial_command_detects_a_wrong_snapshot(reference_dir, tmp_path, capsys):
    trace = json.loads((reference_dir / "spatial_memory_trace.json").read_text())
    trace["trace"][-1]["deleted"] = trace["trace"][-1]["deleted"][1:]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(trace))
    assert main(["spatial", "--trace", str(bad)]) == 1
    assert "12 passed, 1 failed" in capsys.readouterr().out


def _enc(t, quat_xyzw):
    return jnp.asarray(list(t) + list(quat_xyzw) + [1.0, 1.2], jnp.float32)


def test_pose_readings():
    # A camera rotated 90 degrees about y: x-y-z-w quaternion (0, s, 0, s).
    s = np.sqrt(0.5)
    enc = _enc([1.0, 2.0, 3.0], [0.0, s, 0.0, s])
    pos, axis = read_pose(enc, "camera")
    rot = np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], np.float32)  # R for that quaternion
    np.testing.assert_allclose(np.asarray(pos), -rot.T @ np.array([1, 2, 3]), atol=1e-5)
    np.testing.assert_allclose(np.asarray(axis), rot[2], atol=1e-5)
    ref_pos, ref_axis = read_pose(enc, "reference")
    np.testing.assert_allclose(np.asarray(ref_pos), [1, 2, 3])  # the w2c translation, as the official code
    assert abs(float(jnp.linalg.norm(ref_axis)) - 1) < 1e-5


def test_non_finite_pose_joins_no_region_and_leaves_the_grid_alone():
    cfg = SpatialConfig(warmup=3, grid_update=100)
    mem = init_memory(6)
    stored = jnp.zeros((6,), bool)
    poses = [
        _enc([0, 0, 0], [0, 0, 0, 1]),
        _enc([1, 0, 0], [0, 0, 0, 1]),
        jnp.full((9,), jnp.nan),
        _enc([2, 1, 0], [0, 0, 0, 1]),
    ]
    record = jax.jit(record_pose, static_argnums=1)  # as the stream runs it
    eager = mem
    for slot, pose in enumerate(poses):
        stored = stored.at[slot].set(True)
        mem = record(mem, cfg, slot, pose, stored)
        eager = record_pose(eager, cfg, slot, pose, stored)  # op by op: the same memory
    for a, b in zip(jax.tree.leaves(eager), jax.tree.leaves(mem), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not bool(mem.has_pose[2]) and (np.asarray(mem.cell[2]) == NO_CELL).all()
    assert int(mem.num_poses) == 3
    np.testing.assert_allclose(np.asarray(mem.bbox_min), [0, 0, 0])
    np.testing.assert_allclose(np.asarray(mem.bbox_max), [2, 1, 0])
    assert float(mem.grid_size) > 0 and np.isfinite(np.asarray(mem.grid_origin)).all()
