"""Bugs found in review, each reproduced before it was fixed (issue 10)."""

import importlib
import json
import os

import cv2
import numpy as np
import pytest

from rvggt_jax.cli import main


def rvggt(images, weights, out, *flags) -> int:
    """`rvggt reconstruct IMAGES` in-process with the tiny model, budget 1 + 2."""
    return main(["reconstruct", str(images), *weights, "--top-k", "2", "--out", str(out), *map(str, flags)])


@pytest.mark.slow
def test_resume_keeps_the_state_capacity_and_timestamps(images, weights, tmp_path, capsys):
    """Resumed twice (3 frames, then 2 more, then the rest): the state's capacity and the
    frame numbers carry over, and the last part equals one uninterrupted run (8 frames in 6
    slots, so the run after the resumes evicts)."""
    s1, s2 = tmp_path / "s1.npz", tmp_path / "s2.npz"
    assert rvggt(images, weights, tmp_path / "one") == 0
    assert rvggt(images, weights, tmp_path / "a", "--capacity", 6, "--max-frames", 3, "--save-state", s1) == 0
    # Another --capacity on resume is an error, not silently ignored.
    assert rvggt(images, weights, tmp_path / "x", "--capacity", 8, "--resume", s1) == 2
    assert "cannot change it" in capsys.readouterr().err
    # Resumed and saved again: the file records the state's 6 slots and resumes.
    assert rvggt(images, weights, tmp_path / "b", "--resume", s1, "--max-frames", 5, "--save-state", s2) == 0
    assert json.loads(str(np.load(s2)["__meta__"]))["capacity"] == 6
    assert rvggt(images, weights, tmp_path / "c", "--resume", s2) == 0
    cams = json.loads((tmp_path / "c/cameras.json").read_text())["frames"]
    assert [c["frame"] for c in cams] == [5, 6, 7]
    stamps = [line.split()[0] for line in (tmp_path / "c/trajectory.txt").read_text().splitlines()[1:]]
    assert stamps == ["5", "6", "7"]  # TUM timestamps are the frame numbers, as in cameras.json
    assert json.loads((tmp_path / "c/run.json").read_text())["stream"]["capacity"] == 6
    one = json.loads((tmp_path / "one/cameras.json").read_text())["frames"]
    np.testing.assert_allclose([c["pose_enc"] for c in cams], [c["pose_enc"] for c in one[5:]], rtol=1e-5, atol=1e-5)
    depth = lambda o: cv2.imread(str(tmp_path / o / "depth" / "000006.png"), cv2.IMREAD_UNCHANGED).astype(int)  # noqa: E731
    assert np.abs(depth("one") - depth("c")).max() <= 1
    r1 = json.loads((tmp_path / "one/retrieval.json").read_text())["frames"][7]
    r2 = json.loads((tmp_path / "c/retrieval.json").read_text())["frames"][2]
    assert r1["selected"] == r2["selected"]


@pytest.mark.slow
def test_a_resumed_auto_run_keeps_the_saved_states_backend(images, weights, tmp_path, monkeypatch):
    """Backends agree only to rounding: "auto" resuming a state runs the backend the state
    was streamed with, even where the machine's cached choice now names another (another
    run measured on a busy machine), so the resumed stream stays bit for bit one run."""
    from rvggt_jax import attention_choice

    state = tmp_path / "s.npz"
    assert rvggt(images, weights, tmp_path / "a", "--max-frames", 3, "--save-state", state) == 0
    saved = json.loads((tmp_path / "a/run.json").read_text())["stream"]["attention"]
    assert json.loads(str(np.load(state)["__meta__"]))["attention"] == saved
    other = "blocked" if saved != "blocked" else "xla"

    class EveryShape(dict):  # the machine's cache, naming `other` for every shape class
        def get(self, key, default=None):
            return {"backend": other, "timings_ms": {other: 1.0, saved: 2.0}}

    monkeypatch.setattr(attention_choice, "_known", {})
    monkeypatch.setattr(attention_choice, "_read_cache", lambda machine: EveryShape())
    assert rvggt(images, weights, tmp_path / "fresh", "--max-frames", 3) == 0
    fresh = json.loads((tmp_path / "fresh/run.json").read_text())["stream"]
    assert fresh["attention"] == other and fresh["attention_choice"]["how"] == "cached"  # a new run reads the cache
    assert rvggt(images, weights, tmp_path / "b", "--resume", state) == 0
    resumed = json.loads((tmp_path / "b/run.json").read_text())["stream"]
    assert resumed["attention"] == saved and resumed["attention_choice"]["how"] == "saved"


def test_resume_with_another_sampling_is_refused(images, weights, tmp_path, capsys):
    state = tmp_path / "s.npz"
    assert rvggt(images, weights, tmp_path / "a", "--capacity", 6, "--max-frames", 3, "--save-state", state) == 0
    capsys.readouterr()
    assert rvggt(images, weights, tmp_path / "b", "--every", 2, "--resume", state) == 2
    assert "another input or sampling" in capsys.readouterr().err
    other = tmp_path / "other"
    other.mkdir()
    for f in sorted(images.iterdir())[1:]:  # the same folder with its first image gone
        (other / f.name).write_bytes(f.read_bytes())
    meta = json.loads(str(np.load(state)["__meta__"]))
    meta["sampling"]["input"] = str(other.resolve())  # even if the recorded input were this folder...
    arrays = dict(np.load(state))
    arrays["__meta__"] = np.asarray(json.dumps(meta))
    np.savez(tmp_path / "s2.npz", **arrays)
    assert rvggt(other, weights, tmp_path / "c", "--resume", tmp_path / "s2.npz") == 2
    assert "does not line up" in capsys.readouterr().err  # ...its frames are not the ones the state saw


def test_point_export_is_capped(images, weights, tmp_path):
    out = tmp_path / "o"
    flags = ["--capacity", 6, "--conf", 0, "--max-points", 500, "--attention", "blocked", "--colmap-text"]
    assert rvggt(images, weights, out, *flags) == 0
    header = (out / "points.ply").read_bytes()[:300].decode(errors="ignore")
    assert "element vertex 500\n" in header
    run = json.loads((out / "run.json").read_text())
    assert run["points"] == 500 and run["point_export"]["kept_points"] == 8 * 56 * 70
    assert run["point_export"]["thinning"] == "random subset"
    assert run["stream"]["attention"] == "blocked"  # the backend that ran, recorded
    lines = (out / "colmap/sparse/0/points3D.txt").read_text().splitlines()
    assert len(lines) == 501 and lines[1].startswith("1 ") and lines[-1].startswith("500 ")


def test_spool_sample_is_uniform_without_replacement(tmp_path):
    from rvggt_jax.app.exports import PointSpool

    spool = PointSpool(tmp_path)
    for i in range(10):
        xyz = np.arange(i * 1000, (i + 1) * 1000, dtype=np.float32)[:, None].repeat(3, 1)
        spool.add(xyz, np.zeros((1000, 3), np.uint8))
    xyz, _ = spool.sample(2000)
    assert len(xyz) == 2000 and len(np.unique(xyz[:, 0])) == 2000
    assert 0.3 < np.mean(xyz[:, 0] < 5000) < 0.7  # both halves of the video are represented
    assert len(spool.sample(0)[0]) == 10_000
    spool.close()
    assert spool._file.closed and spool._depths.closed  # nameless temporaries: closing frees them
    assert not list(tmp_path.iterdir())


def test_writing_files_never_touches_the_umask(tmp_path, monkeypatch):
    """Bug: importing the exports set os.umask(0) (process-wide) to read it."""
    import rvggt_jax.app.exports as exports
    import rvggt_jax.files as files

    current = os.umask(0o022)
    os.umask(current)

    def forbidden(*_):
        raise AssertionError("os.umask called")

    monkeypatch.setattr(os, "umask", forbidden)
    importlib.reload(files)
    importlib.reload(exports)
    files.atomic_write(tmp_path / "a.txt", "x")
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o666 & ~current
    monkeypatch.undo()
    importlib.reload(files)
    importlib.reload(exports)


def test_a_given_config_must_match_a_converted_file(reference_dir, tiny_cfg, tmp_path):
    """Bug: a config passed with a converted file was never checked against its metadata."""
    import dataclasses

    import rvggt_jax
    from rvggt_jax.porting.convert import ConversionError, convert_file

    converted = tmp_path / "tiny.safetensors"
    convert_file(reference_dir / "tiny_checkpoint.safetensors", converted, tiny_cfg, show_progress=False)
    assert rvggt_jax.load(converted, tiny_cfg)[0] == tiny_cfg
    with pytest.raises(ConversionError, match="num_heads: given 2 vs file 4"):
        rvggt_jax.load(converted, dataclasses.replace(tiny_cfg, num_heads=2))


def test_tiny_preset_is_the_fixture_config(reference_dir):
    from rvggt_jax.config import ModelConfig
    from rvggt_jax.presets import PRESETS

    assert PRESETS["tiny"][0] == ModelConfig.from_json(reference_dir / "tiny_config.json")


def test_points_from_depth_unproject_with_the_given_intrinsics(images, weights, tmp_path):
    """--points depth / --intrinsics: the exported points are the depth maps unprojected
    with the camera (the given intrinsics mapped through the preprocessing), recorded in
    run.json; the preprocessing maps input pixel centres to model pixel centres."""
    import json

    import cv2

    from rvggt_jax.cli import main
    from rvggt_jax.pose import intrinsics_after_preprocess, unproject_depth

    k = intrinsics_after_preprocess((100.0, 90.0, 69.5, 55.5), (112, 140), (56, 70))
    np.testing.assert_allclose(k[[0, 1, 0, 1], [0, 1, 2, 2]], [50.0, 45.0, 34.5, 27.5])  # centre stays the centre
    out = tmp_path / "o"
    args = ["reconstruct", str(images), *weights, "--out", str(out), "--max-frames", "2", "--conf", "0"]
    assert main([*args, "--intrinsics", "80,80,35,28", "--no-colmap-images"]) == 0
    record = json.loads((out / "run.json").read_text())
    assert record["points_from"] == "depth" and record["intrinsics_given"] == [80.0, 80.0, 35.0, 28.0]
    # Frame 0's camera is the world frame: its depth unprojected with K gives the exported points.
    depth = cv2.imread(str(out / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000.0
    cam0 = json.loads((out / "cameras.json").read_text())["frames"][0]
    src = cv2.imread(str(images / "img_000.png"))
    k0 = intrinsics_after_preprocess((80.0, 80.0, 35.0, 28.0), src.shape[:2], depth.shape)
    expect = unproject_depth(depth, k0, np.asarray(cam0["c2w"]))
    import trimesh

    got = np.asarray(trimesh.load(out / "points.ply").vertices)
    near = np.min(np.linalg.norm(got[:200, None] - expect.reshape(-1, 3)[None], axis=-1), axis=1)
    assert np.median(near) < 5e-3 * max(1.0, float(np.abs(expect).max()))  # frame 0's points are among them
    bad = ["reconstruct", str(images), *weights, "--out", str(tmp_path / "bad"), "--intrinsics", "0,1,2,3"]
    assert main(bad) == 2
    assert not (tmp_path / "bad").exists()  # refused before anything was made


@pytest.mark.xla_defaults
@pytest.mark.slow
@pytest.mark.parametrize("repeated", [(3, 1, 1, 0), (2, 2, 2, 2)])
def test_dpt_heads_read_a_repeated_layer_at_every_index(repeated):
    """A config naming one aggregator layer several times (the "small" preset's (0, 1, 1, 1))
    hands the DPT heads that layer's tokens at each index, as the official head reads
    them; the direct per-layer reference is the same model with four distinct layers."""
    import dataclasses
    import functools

    import jax
    import jax.numpy as jnp

    from rvggt_jax.nn import aggregator
    from rvggt_jax.params import init_params
    from rvggt_jax.presets import PRESETS
    from rvggt_jax.state import init_state
    from rvggt_jax.testing import random_frames

    distinct = dataclasses.replace(PRESETS["tiny"][0], dpt_layers=(0, 1, 2, 3))
    params = init_params(distinct, jax.random.PRNGKey(0))["aggregator"]
    image = jnp.asarray(random_frames(1, 28, 28)[0])
    history = init_state(distinct, (28, 28), 2).history(jnp.zeros((2,), jnp.int32), jnp.zeros((2,), bool))

    @functools.partial(jax.jit, static_argnums=0)  # one compile a config (op by op: hundreds)
    def dpt_tokens(cfg):
        first = aggregator.first_layer(params, cfg, image, is_first=True)
        return aggregator.finish(params, cfg, first, history).dpt_tokens

    per_layer = np.asarray(dpt_tokens(distinct))  # [4, P, 2C]: layers 0..3
    got = np.asarray(dpt_tokens(dataclasses.replace(distinct, dpt_layers=repeated)))
    assert np.all(np.abs(per_layer).max(axis=(1, 2)) > 0)
    for row, layer in enumerate(repeated):
        np.testing.assert_array_equal(got[row], per_layer[layer], err_msg=f"row {row} = layer {layer}")
