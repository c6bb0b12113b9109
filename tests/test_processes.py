"""Two local processes (jax.distributed on 127.0.0.1, started and stopped by the test):
an evaluation grid split over them gives the single process's results.json and table,
and `stream_batch` over a two-host mesh gives every stream what it gives alone."""

import functools
import json
import textwrap
from pathlib import Path

import numpy as np
import pytest
from conftest import host_devices_env
from process_runs import Run, free_port, process_flags

from rvggt_jax.eval import synthetic

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def _run_together(argvs: list[list], tmp_path: Path, env: dict | None = None, timeout: float = 600) -> list[str]:
    runs = [Run(argv, tmp_path / f"process-{i}.log", env=env, cwd=REPO) for i, argv in enumerate(argvs)]
    logs = [r.communicate(timeout)[0] for r in runs]
    assert [r.returncode for r in runs] == [0] * len(runs), "\n---\n".join(log[-3000:] for log in logs)
    return logs


def test_evaluation_grid_over_two_processes_equals_one(reference_dir, tmp_path, capsys):
    root = tmp_path / "tum"
    for name in ("rgbd_dataset_freiburg3_a", "rgbd_dataset_freiburg3_b"):
        synthetic.write_tum(root, n=5, seq=name)
    grid = [
        "-m",
        "experiments.eval_pose",
        "--dataset",
        "tum",
        "--root",
        root,
        "--weights",
        reference_dir / "tiny_checkpoint.safetensors",
        "--config",
        reference_dir / "tiny_config.json",
        "--frames",
        "5",
        "--policy",
        "segment",
        "window",
        "--top-k",
        "2",
        "--width",  # the former flag, kept for a release
        "70",
        # One backend named for every process: "auto" is measured, and processes timing
        # it at once under load may pick different ones (the same result up to float
        # summation order, not the same bits).
        "--attention",
        "blocked",
    ]
    from experiments.eval_pose import main as eval_main

    eval_main([*map(str, grid[2:]), "--out", str(tmp_path / "one")])  # alone, in this process (its results below)
    assert "--width is deprecated; use --size 70" in capsys.readouterr().err
    port = free_port()
    logs = _run_together([[*grid, "--out", tmp_path / "two", *process_flags(port, 2, i)] for i in range(2)], tmp_path)
    # 2 policies x 2 sequences: each process scored two cells of its own, both of one
    # policy (neighbouring cells: one stream program a process).
    scored = [[line.split()[0] for line in log.splitlines() if "rgbd_dataset_freiburg3_" in line] for log in logs]
    assert scored == [["segment", "segment"], ["window", "window"]], logs
    one = json.loads((tmp_path / "one/results.json").read_text())
    two = json.loads((tmp_path / "two/results.json").read_text())
    assert two["results"] == one["results"]
    assert (one["processes"], two["processes"]) == (1, 2)
    assert two["args"] == one["args"] | {"out": str(tmp_path / "two")}
    assert set(one["results"]["window"]["5"]["sequences"]) == {"rgbd_dataset_freiburg3_a", "rgbd_dataset_freiburg3_b"}
    assert (tmp_path / "two/results.md").read_text() == (tmp_path / "one/results.md").read_text()
    assert "| segment |" in (tmp_path / "one/results.md").read_text()
    assert all(np.isfinite(one["results"]["segment"]["5"]["mean"][k]) for k in ("ate", "rpe_trans", "rpe_rot"))
    assert not (tmp_path / "two/.grid").exists()  # the gathering files are gone once the results are written


HOST = textwrap.dedent("""
    import sys
    import jax, numpy as np
    jax.distributed.initialize(sys.argv[1], 2, int(sys.argv[2]), initialization_timeout=120)
    import rvggt_jax
    from rvggt_jax.params import unflatten
    from rvggt_jax.testing import SMALL_CAPACITY, SMALL_HW, random_frames, small_config, small_options
    me = jax.process_index()
    assert len(jax.devices()) == 4 and len(jax.local_devices()) == 2, jax.devices()
    cfg, params = small_config(), unflatten(dict(np.load(sys.argv[4])))  # the test's model, not drawn again
    options = small_options()
    # This host's two streams: global streams 2 * me and 2 * me + 1.
    frames = np.stack([random_frames(4, *SMALL_HW, seed=10 + 2 * me + j) for j in range(2)])
    states, first = rvggt_jax.stream_batch(params, frames[:, :2], cfg=cfg, options=options, capacity=SMALL_CAPACITY)
    states, second = rvggt_jax.stream_batch(params, frames[:, 2:], cfg=cfg, options=options, states=states)
    assert first["depth"].shape[0] == 4 and not first["depth"].is_fully_addressable  # one global batch
    # Each device holds exactly one stream, and only this host's.
    shards = states.k.addressable_shards
    assert len(shards) == 2 and {sh.index[0].start for sh in shards} == {2 * me, 2 * me + 1}, shards
    assert {tuple(sh.data.shape)[0] for sh in shards} == {1}
    mine = [rvggt_jax.local_streams(o) for o in (first, second)]
    alone = np.load(sys.argv[3])  # each stream alone, streamed by the test in its own process
    for j in range(2):
        for k in ("pose_enc", "depth", "world_points_conf", "selected"):
            both = np.concatenate([mine[0][k][j], mine[1][k][j]])
            np.testing.assert_allclose(both, alone[k][2 * me + j], rtol=1e-5, atol=1e-5)
    assert not np.allclose(mine[0]["depth"][0], mine[0]["depth"][1])  # the streams really differ
    print("OK host", me, flush=True)
    jax.distributed.shutdown()
""")


def test_stream_batch_over_two_hosts_equals_each_stream_alone(small_model, tmp_path):
    import rvggt_jax
    from rvggt_jax.params import flatten
    from rvggt_jax.testing import SMALL_CAPACITY, SMALL_HW, random_frames, small_options

    cfg, params = small_model
    stream = functools.partial(rvggt_jax.stream, cfg=cfg, options=small_options(), capacity=SMALL_CAPACITY)
    alone = [stream(params, random_frames(4, *SMALL_HW, seed=10 + i))[1] for i in range(4)]  # the canonical program
    keys = ("pose_enc", "depth", "world_points_conf", "selected")
    np.savez(tmp_path / "alone.npz", **{k: np.stack([np.asarray(a[k]) for a in alone]) for k in keys})
    np.savez(tmp_path / "params.npz", **{k: np.asarray(v) for k, v in flatten(params).items()})
    env = host_devices_env(2)
    coordinator = f"127.0.0.1:{free_port()}"
    argv = [["-c", HOST, coordinator, str(i), tmp_path / "alone.npz", tmp_path / "params.npz"] for i in range(2)]
    logs = _run_together(argv, tmp_path, env=env)
    assert ["OK host 0" in logs[0], "OK host 1" in logs[1]] == [True, True], logs
