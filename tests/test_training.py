"""The trainer on a micro config: its loss falls in 20 steps, a run stopped and resumed
equals the uninterrupted run bit for bit, frozen parameters stay put, two devices give
the single device's loss and parameters, and SIGTERM saves a checkpoint."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from rvggt_jax.data.clips import SceneDataset
from rvggt_jax.errors import UserError
from rvggt_jax.params import flatten, init_params
from rvggt_jax.presets import PRESETS
from rvggt_jax.training import checkpoints, run
from rvggt_jax.training.trainer import TrainConfig, init_state, optimiser

CFG, SIZE = PRESETS["small"]  # 28 x 28 frames
TC = TrainConfig(steps=20, batch=2, lr=2e-3, warmup=0.1, seed=0)
FRAMES = 3


def _dataset():
    return SceneDataset(seed=0, frames=FRAMES, size=SIZE, sequence_length=12, per_sequence=4)


def _train(out, tc=TC, until=None):
    params = init_params(CFG, jax.random.key(tc.seed))
    return run.train(out, CFG, tc, _dataset(), params, {"test": True}, until=until, checkpoint_every=5, log_every=1)


def _log(out) -> list[dict]:
    return [json.loads(line) for line in (Path(out) / "log.jsonl").read_text().splitlines()]


def _params(out) -> dict:
    like = init_state(TC, init_params(CFG, jax.random.key(0)))
    state, _ = checkpoints.load(Path(out) / "checkpoint.npz", like)
    return {k: np.asarray(v) for k, v in flatten(state.params).items()}


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("uninterrupted")
    result = _train(out)
    assert result.signum is None and int(result.state.step) == TC.steps
    return out


def test_the_loss_falls(uninterrupted):
    totals = [r["total"] for r in _log(uninterrupted)]
    assert len(totals) == TC.steps
    assert np.mean(totals[-5:]) < 0.8 * np.mean(totals[:5]), totals
    assert (uninterrupted / "loss.png").stat().st_size > 1000
    assert (uninterrupted / "model.safetensors").exists()


def test_a_resumed_run_equals_the_uninterrupted_one_bit_for_bit(uninterrupted, tmp_path):
    first = _train(tmp_path, until=10)
    assert int(first.state.step) == 10
    second = _train(tmp_path)  # picks up OUT/checkpoint.npz at step 10
    assert second.started_at == 10 and int(second.state.step) == TC.steps
    a, b = _params(uninterrupted), _params(tmp_path)
    assert a.keys() == b.keys()
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    drop = lambda rows: [{k: v for k, v in r.items() if k != "s_per_step"} for r in rows]  # noqa: E731
    assert drop(_log(tmp_path)) == drop(_log(uninterrupted))
    # Another training config in the same folder is refused, not silently mixed.
    with pytest.raises(UserError, match="another model or training config"):
        _train(tmp_path, dataclasses.replace(TC, lr=1e-3))


def test_frozen_parameters_do_not_move():
    """The optimiser gives leaves matching --freeze patterns exactly zero updates (and no
    weight decay), every other leaf a non-zero one; a pattern matching nothing is refused."""
    tc = dataclasses.replace(TC, freeze=("camera_head/*",))
    params = init_params(CFG, jax.random.key(0))
    grads = jax.tree.map(lambda p: jax.numpy.ones_like(p), params)
    opt = optimiser(tc, params)
    state = opt.init(params)
    for _ in range(3):
        updates, state = jax.jit(opt.update)(grads, state, params)
    flat = {k: np.asarray(v) for k, v in flatten(updates).items()}
    frozen = [k for k in flat if k.startswith("camera_head/")]
    assert frozen and all(not flat[k].any() for k in frozen)
    assert all(flat[k].all() for k in flat if k not in frozen)
    with pytest.raises(ValueError, match="matches no parameter"):
        optimiser(dataclasses.replace(TC, freeze=("camera_haed/*",)), params)


def _cli(out, *extra, devices=1, **popen):
    env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}", "JAX_PLATFORMS": "cpu"}
    command = [sys.executable, "-m", "rvggt_jax.cli", "train", "--out", str(out), "--config", "small"]
    command += ["--frames", str(FRAMES), "--batch", "2", "--log-every", "1", *extra]
    return subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **popen)


@pytest.mark.slow
def test_two_devices_give_the_single_device_run(tmp_path):
    """The first 5 steps data parallel over 2 host devices (a process of its own) against
    the same steps on 1: the same loss at every step up to float summation order (the
    gradient's all-reduce), and the same parameters. Parameters are compared by their
    whole update: Adam divides each gradient entry by its own running size, so entries that
    are rounding noise move by about lr whatever their sign (and over many steps the two
    runs drift apart as any two float orders do; 5 steps stay within 1e-5)."""
    until = 5
    _train(tmp_path / "one", until=until)  # the step compiled for 1 device is cached
    script = (
        f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import jax, test_training as t; "
        f"assert jax.device_count() == 2; t._train({str(tmp_path / 'two')!r}, until={until})"
    )
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu"}
    done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=1200)
    assert done.returncode == 0, done.stderr[-2000:]
    one, two = _log(tmp_path / "one"), _log(tmp_path / "two")
    assert [r["step"] for r in one] == [r["step"] for r in two] == list(range(1, until + 1))
    np.testing.assert_allclose([r["total"] for r in two], [r["total"] for r in one], rtol=1e-5)
    start = {k: np.asarray(v) for k, v in flatten(init_params(CFG, jax.random.key(TC.seed))).items()}
    a, b = _params(tmp_path / "one"), _params(tmp_path / "two")
    update = np.sqrt(sum(np.sum((a[k] - start[k]) ** 2) for k in a))
    apart = np.sqrt(sum(np.sum((a[k] - b[k]) ** 2) for k in a))
    assert update > 0 and apart < 1e-3 * update, (apart, update)


@pytest.mark.slow
def test_sigterm_saves_a_checkpoint_and_the_run_resumes(tmp_path):
    proc = _cli(tmp_path, "--steps", "100000")
    log = tmp_path / "log.jsonl"
    for line in proc.stderr:  # the progress line of step 1 says the loop is running
        if line.startswith("step "):
            break
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 128 + signal.SIGTERM, err[-2000:]
    assert "run the same command to resume" in err
    saved = checkpoints.read_meta(tmp_path / "checkpoint.npz")
    assert saved["train"]["steps"] == 100000
    step = int(np.load(tmp_path / "checkpoint.npz")["step"])
    assert 1 <= step < 100000 and _log(tmp_path)[-1]["step"] == step
    assert log.exists()
    resumed = _cli(tmp_path, "--steps", "100000", "--until", str(step + 1))
    _, err = resumed.communicate(timeout=600)
    assert resumed.returncode == 0, err[-2000:]
    assert int(np.load(tmp_path / "checkpoint.npz")["step"]) == step + 1
