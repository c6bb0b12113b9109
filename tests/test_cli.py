"""`rvggt` through the real command: inputs, exports, errors, resume."""

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
from conftest import CANONICAL_RUN, without_flag

from rvggt_jax.cli import main
from rvggt_jax.testing import write_images


@pytest.mark.slow
def test_reconstruct_image_folder_writes_every_export(images, weights, tmp_path):
    out = tmp_path / "out"
    assert (
        main(
            [
                "reconstruct",
                str(images),
                *weights,
                "--out",
                str(out),
                "--voxel",
                "0.05",
            ]
        )
        == 0
    )
    for name in (
        "points.ply",
        "scene.glb",
        "cameras.json",
        "trajectory.txt",
        "retrieval.json",
        "run.json",
        "colmap/sparse/0/cameras.bin",
        "colmap/sparse/0/images.bin",
        "colmap/sparse/0/points3D.bin",
        "transforms.json",
        "depth/000000.png",
        "depth/000007_conf.npy",
    ):
        assert (out / name).is_file(), name
    cams = json.loads((out / "cameras.json").read_text())["frames"]
    assert len(cams) == 8 and np.asarray(cams[0]["w2c"]).shape == (3, 4)
    assert cams[0]["image_size_hw"] == [56, 70]
    depth = cv2.imread(str(out / "depth/000003.png"), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and depth.shape == (56, 70)
    assert len((out / "trajectory.txt").read_text().strip().splitlines()) == 9
    ret = json.loads((out / "retrieval.json").read_text())["frames"]
    assert ret[0]["selected"] == [] and len(ret[7]["selected"]) == 3  # budget anchor 1 + top-k 2 (the canonical run)
    header = (out / "points.ply").read_bytes()[:200].decode(errors="ignore")
    assert "element vertex" in header
    import trimesh

    scene, cloud = trimesh.load(out / "scene.glb"), trimesh.load(out / "points.ply")
    np.testing.assert_array_equal(scene.geometry["points"].vertices, cloud.vertices)  # the same capped cloud
    np.testing.assert_array_equal(np.asarray(scene.geometry["points"].colors), np.asarray(cloud.colors))
    from rvggt_jax.app.exports import frustum_mesh

    drawn = [  # the cameras with a finite pyramid (random weights give some degenerate ones; null: NaN)
        f"camera_{i:06d}"
        for i, c in enumerate(cams)
        if np.isfinite(
            frustum_mesh(np.asarray(c["c2w"], float), np.asarray(c["intrinsics"], float), (56, 70), 1)[0]
        ).all()
    ]
    assert drawn and sorted(scene.geometry) == [*drawn, "points"]
    run = json.loads((out / "run.json").read_text())
    assert run["frames"] == 8 and run["timings"]["total_s"] > 0
    assert not list(out.glob("**/*.part"))  # (the spools are nameless temporary files: never in --out)


@pytest.mark.slow
def test_reconstruct_video_with_sampling(tmp_path, weights):
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (70, 56))
    rng = np.random.default_rng(1)
    for _ in range(12):
        writer.write(rng.integers(0, 255, (56, 70, 3), dtype=np.uint8))
    writer.release()
    out = tmp_path / "v"
    assert (
        main(
            [
                "reconstruct",
                str(video),
                *weights,
                "--out",
                str(out),
                "--every",
                "3",
                "--max-frames",
                "3",
            ]
        )
        == 0
    )
    cams = json.loads((out / "cameras.json").read_text())["frames"]
    assert [c["name"] for c in cams] == ["clip_000000", "clip_000003", "clip_000006"]


def test_glob_and_mixed_sizes_warn(tmp_path, weights, capsys):
    folder = write_images(tmp_path / "mix", 3)
    cv2.imwrite(str(folder / "img_999.png"), np.zeros((98, 98, 3), np.uint8))  # square: 70x70 after preprocessing
    code = main(["reconstruct", str(folder / "*.png"), *weights, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 0, err
    assert "warning" in err and "resizing" in err


# Bad input (one line, exit 2, nothing touched): tests/test_hostile_inputs.py, case by case.


@pytest.mark.slow
def test_demo_runs_without_download(tmp_path, capsys):
    code = main(["demo", "--out", str(tmp_path / "demo"), "--frames", "6"])
    assert code == 0 and "not the official StreamVGGT model" in capsys.readouterr().out
    assert (tmp_path / "demo" / "points.ply").is_file()


@pytest.mark.slow
def test_without_a_compiler_the_run_says_so_in_one_line_and_measures_the_others(images, weights, tmp_path):
    """The CPU's C++ kernel is built on first use: with no compiler the run goes on with
    the faster of the other CPU backends (measured), says why in one warning line, and
    records the choice with its timings in run.json."""
    import os

    env = dict(os.environ, CXX=str(tmp_path / "no-compiler"), RVGGT_CACHE_DIR=str(tmp_path / "cache"))
    out = tmp_path / "out"
    args = ["reconstruct", images, *weights, "--top-k", 2, "--capacity", 6, "--max-frames", 3, "--out", out]
    r = subprocess.run(
        [sys.executable, "-m", "rvggt_jax.cli", *map(str, args)], capture_output=True, text=True, env=env
    )
    assert r.returncode == 0, r.stderr
    mentions = [line for line in r.stderr.splitlines() if "cpu-flash" in line]
    assert mentions and all(m.startswith("warning: attention 'cpu-flash' needs a C++ compiler") for m in mentions)
    assert "Traceback" not in r.stderr
    stream = json.loads((out / "run.json").read_text())["stream"]
    choice = stream["attention_choice"]
    assert choice["how"] == "measured" and set(choice["timings_ms"]) == {"blocked", "xla"}
    # The fastest measured (the record rounds to microseconds: two may tie there).
    assert stream["attention"] == choice["backend"]
    assert choice["timings_ms"][choice["backend"]] == min(choice["timings_ms"].values())
    assert "needs a C++ compiler" in choice["skipped"]["cpu-flash"]
    assert f"attention: {stream['attention']} (measured: " in r.stdout


@pytest.mark.slow
def test_without_capacity_the_stream_gets_the_most_slots_that_fit_half_the_memory(
    images, reference_dir, tmp_path, capsys, monkeypatch
):
    """No --capacity: the most slots (at most 128) whose state fits half of the memory the
    process may use, printed and recorded; the smallest useful stream that does not fit
    is one line naming real flags; a given --capacity is checked against the state
    counted once (the driver donates it)."""
    import jax
    import jax.numpy as jnp

    from rvggt_jax.app import resume, stream_loop
    from rvggt_jax.config import ModelConfig
    from rvggt_jax.state import init_state

    cfg = ModelConfig.from_json(reference_dir / "tiny_config.json")
    nbytes = lambda c: jax.eval_shape(lambda: init_state(cfg, (56, 70), c, jnp.float32)).nbytes  # noqa: E731
    per_slot, fixed = nbytes(2) - nbytes(1), 2 * nbytes(1) - nbytes(2)
    flags = ["--weights", str(reference_dir / "tiny_checkpoint.safetensors"), "--config"]
    flags += [str(reference_dir / "tiny_config.json"), "--size", "70", *without_flag(CANONICAL_RUN, "--capacity")]
    flags += ["--max-frames", "3"]

    def run(limit, *extra):
        monkeypatch.setattr(resume, "memory_limit_bytes", lambda: limit)
        out = tmp_path / f"o{len(list(tmp_path.iterdir()))}"
        code = main(["reconstruct", str(images), *flags, *extra, "--out", str(out)])
        return code, capsys.readouterr(), out

    # Half holds exactly 6 slots: the canonical run's capacity, so its compiled program.
    code, printed, out = run(2 * (fixed + 6 * per_slot) + per_slot // 2)
    assert code == 0, printed.err
    stream = json.loads((out / "run.json").read_text())["stream"]
    assert stream["capacity"] == 6 and stream["capacity_from"].startswith("fitted to half of the")
    assert "stream memory: 6 history slots" in printed.out
    asked = {}
    with monkeypatch.context() as m:  # the most is 128, handed to the driver, which is not run here
        m.setattr(stream_loop, "stream_chunks", lambda *args, **kwargs: asked.update(kwargs) or iter(()))
        code, printed, _ = run(2**50, "--attention", "blocked")
    assert code == 2 and "stream memory: 128 history slots" in printed.out and "no frames were finished" in printed.err
    assert asked["capacity"] == 128 and asked["state"] is None
    code, printed, _ = run(2 * (fixed + 3 * per_slot))  # the budget of 3 fits, budget + 1 does not
    assert code == 2 and printed.err.count("\n") == 1 and "the smallest stream (4 slots" in printed.err
    assert "--size" in printed.err and "--cache-dtype int8" in printed.err
    # Given: the state alone must fit (twice would be refused at 1.5x, once is not).
    code, printed, _ = run(int(1.5 * nbytes(6)), "--capacity", "6")
    assert code == 0, printed.err
    code, printed, _ = run(nbytes(6) - 1, "--capacity", "6")
    assert code == 2 and "--capacity 6 needs" in printed.err and "use a smaller --capacity" in printed.err
