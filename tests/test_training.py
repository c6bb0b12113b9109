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
from conftest import host_devices_env

from rvggt_jax.data.clips import SceneDataset
from rvggt_jax.errors import UserError
from rvggt_jax.params import flatten, init_params
from rvggt_jax.presets import PRESETS
from rvggt_jax.training import checkpoints, run
from rvggt_jax.training.init import training_params
from rvggt_jax.training.trainer import TrainConfig, init_state, optimiser

CFG, SIZE = PRESETS["small"]  # 28 x 28 frames
TC = TrainConfig(steps=20, batch=2, lr=2e-3, warmup=0.1, seed=0)
FRAMES = 3


def _dataset():
    return SceneDataset(seed=0, frames=FRAMES, size=SIZE, sequence_length=12, per_sequence=4)


def _train(out, tc=TC, until=None, init=training_params):
    params = init(CFG, jax.random.key(tc.seed))  # training_params: what `rvggt train` starts from
    plan = run.RunPlan(until=until, checkpoint_every=5, log_every=1)
    return run.train(out, CFG, tc, _dataset(), params, {"test": True}, plan)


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


@pytest.mark.slow
def test_the_loss_falls(uninterrupted):
    totals = [r["total"] for r in _log(uninterrupted)]
    assert len(totals) == TC.steps
    assert np.mean(totals[-5:]) < 0.8 * np.mean(totals[:5]), totals
    assert (uninterrupted / "loss.png").stat().st_size > 1000
    assert (uninterrupted / "model.safetensors").exists()


@pytest.mark.slow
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
    # Another training config or other data in the same folder is refused, not silently mixed.
    with pytest.raises(UserError, match="another model, training config or data"):
        _train(tmp_path, dataclasses.replace(TC, lr=1e-3))
    params = init_params(CFG, jax.random.key(TC.seed))
    with pytest.raises(UserError, match="another model, training config or data"):
        run.train(tmp_path, CFG, TC, _dataset(), params, {"test": True, "frames": 2}, run.RunPlan())


def test_a_checkpoint_from_before_an_option_resumes_under_its_default():
    """A run saved before `loss_weights` (training config) or `interleave` / `revisits`
    (data record) were recorded trained with their defaults: its record, without them,
    is the same command's now; a record that differs in any of them, or in the clips'
    frames, is another run."""
    data = {"kind": "procedural rooms", "seed": 0, "frames": 8, "size": [84, 112], "max_stride": 3, "max_turn": 90.0}
    now = {"model": CFG.to_dict(), "train": dataclasses.asdict(TC), "data": {**data, "interleave": 16, "revisits": 0.0}}
    saved = json.loads(json.dumps(now))
    del saved["train"]["loss_weights"], saved["data"]["interleave"], saved["data"]["revisits"]
    assert run._same_run(saved, now)
    other_weights = {**now, "train": dataclasses.asdict(dataclasses.replace(TC, loss_weights=(5.0, 0.0, 0.0)))}
    assert not run._same_run(saved, other_weights)
    for change in ({"revisits": 0.5}, {"interleave": 1}, {"frames": 12}):
        assert not run._same_run(saved, {**now, "data": {**now["data"], **change}}), change
    for damaged in ([], {**saved, "data": "x"}, {**saved, "train": None}):  # another run, not a crash
        assert not run._same_run(damaged, now)


@pytest.mark.parametrize("weights", ["1,2", "1,x,1", "0,0,0", "-1,1,1", "inf,1,1", "nan,1,1"])
def test_bad_loss_weights_are_one_line_errors(weights, tmp_path, capsys):
    from rvggt_jax.cli import main

    assert main(["train", "--out", str(tmp_path / "o"), "--config", "small", f"--loss-weights={weights}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--loss-weights" in err[0], err
    assert not (tmp_path / "o").exists()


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


@pytest.mark.slow
def test_two_devices_give_the_single_device_run(tmp_path):
    """The first 3 steps data parallel over 2 host devices (a process of its own) against
    the same steps on 1: the same loss at every step up to float summation order (the
    gradient's all-reduce), and the same parameters entry by entry but for the few whose
    gradient is rounding noise (below). Over many steps the two runs drift apart as any
    two float orders do: 3 steps stay within 1e-5, and by step 5 Adam has grown the
    rounding to 3e-4."""
    until = 3
    # From the test init: its gradients stand well above float rounding in nearly every
    # entry, so the two summation orders agree entry by entry (from training.init's 0.01
    # layer scales, a few dozen more entries carry rounding-sized gradients and flip).
    _train(tmp_path / "one", until=until, init=init_params)  # the step compiled for 1 device is cached
    script = (
        f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import jax, test_training as t; "
        f"assert jax.device_count() == 2; t._train({str(tmp_path / 'two')!r}, until={until}, init=t.init_params)"
    )
    env = host_devices_env(2)
    done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=1200)
    assert done.returncode == 0, done.stderr[-2000:]
    one, two = _log(tmp_path / "one"), _log(tmp_path / "two")
    assert [r["step"] for r in one] == [r["step"] for r in two] == list(range(1, until + 1))
    np.testing.assert_allclose([r["total"] for r in two], [r["total"] for r in one], rtol=1e-5)
    start = {k: np.asarray(v) for k, v in flatten(init_params(CFG, jax.random.key(TC.seed))).items()}
    a, b = _params(tmp_path / "one"), _params(tmp_path / "two")
    moved = np.concatenate([np.abs(a[k] - start[k]).ravel() for k in a])
    apart = np.concatenate([np.abs(a[k] - b[k]).ravel() for k in a])
    # Adam moves an entry about lr a step whatever its gradient's size, so an entry whose
    # gradient is rounding noise can flip sign between the two summation orders and land
    # 2 lr apart. Such entries are a handful (1 of 256,680 here); a wrong all-reduce (one
    # shard's gradient, a sum for a mean) moves most entries differently.
    assert np.mean(moved) > 0.5 * TC.lr  # the runs trained
    where = {k: int(np.sum(np.abs(a[k] - b[k]) > 0.1 * TC.lr)) for k in a}
    assert np.mean(apart > 0.1 * TC.lr) < 1e-4, {k: n for k, n in where.items() if n}


class _SignalOnFirstStep:
    """sys.stderr that sends this process SIGTERM as the first progress line is written:
    the signal lands at a known point (step 1 done), not after a sleep."""

    def __init__(self, stream):
        self.stream, self.text, self.sent = stream, [], False

    def write(self, s):
        self.text.append(s)
        if s.startswith("step ") and not self.sent:
            self.sent = True
            os.kill(os.getpid(), signal.SIGTERM)
        return self.stream.write(s)

    def flush(self):
        self.stream.flush()


@pytest.mark.slow
@pytest.mark.usefixtures("signals_at_their_defaults")
def test_sigterm_saves_a_checkpoint_and_the_run_resumes(tmp_path, monkeypatch):
    """`rvggt train` (in this process: its step is the one the tests above compiled) gets
    SIGTERM after step 1: it saves a checkpoint at step 1, says how to resume and exits
    128 + 15; the same command with --until 2 goes on from it."""
    from rvggt_jax.cli import main

    command = ["train", "--out", str(tmp_path), "--config", "small", "--frames", str(FRAMES), "--batch", "2"]
    command += ["--log-every", "1", "--steps", "100000"]
    stderr = _SignalOnFirstStep(sys.stderr)
    monkeypatch.setattr(sys, "stderr", stderr)
    assert main(command) == 128 + signal.SIGTERM
    assert stderr.sent and "run the same command to resume" in "".join(stderr.text)
    saved = checkpoints.read_meta(tmp_path / "checkpoint.npz")
    assert saved["train"]["steps"] == 100000
    assert int(np.load(tmp_path / "checkpoint.npz")["step"]) == 1 and _log(tmp_path)[-1]["step"] == 1
    monkeypatch.setattr(sys, "stderr", stderr.stream)
    assert main([*command, "--until", "2"]) == 0
    assert int(np.load(tmp_path / "checkpoint.npz")["step"]) == 2 and [r["step"] for r in _log(tmp_path)] == [1, 2]


@pytest.mark.slow
def test_the_training_init_starts_every_block_near_the_identity():
    """`rvggt train` starts from `training.init` (layer scales 0.01, tiny special tokens),
    not the parity tests' init (layer scales 0.5), from which training collapsed to one
    depth map and one pose for every frame. With every residual branch scaled by 0.01,
    the aggregator's last-layer patch tokens are its DINO patch tokens, in both halves
    (frame and global), to a few percent; from the test init they are not. The init is
    float32, fixed by its key, and differs between keys."""
    from rvggt_jax.nn.dino import patch_tokens
    from rvggt_jax.training.clip import clip_tokens

    cfg, size = PRESETS["tiny"]
    images = jax.random.uniform(jax.random.key(1), (3, *size, 3))
    ns, c = cfg.num_special_tokens, cfg.embed_dim

    @jax.jit
    def tokens(params):
        dino = jax.vmap(lambda im: patch_tokens(params["aggregator"]["patch_embed"], cfg, im))(images)
        return dino, clip_tokens(params, images, cfg=cfg)[1][:, ns:]  # [S, P, C], [S, P, 2C]

    def departure(params):
        dino, last = tokens(params)
        size_of = lambda a: np.linalg.norm(np.asarray(a), axis=-1).mean()  # noqa: E731
        return max(size_of(last[..., :c] - dino) / size_of(dino), size_of(last[..., c:] - dino) / size_of(dino))

    fresh = training_params(cfg, jax.random.key(0))
    assert departure(fresh) < 0.05
    assert departure(init_params(cfg, jax.random.key(0))) > 0.3
    flat, again = flatten(fresh), flatten(training_params(cfg, jax.random.key(0)))
    assert all(v.dtype == np.float32 and np.array_equal(v, again[k]) for k, v in flat.items())
    other = flatten(training_params(cfg, jax.random.key(1)))
    kernel = "aggregator/frame_blocks/mlp/fc1/kernel"
    assert not np.array_equal(flat[kernel], other[kernel])
