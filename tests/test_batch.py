"""`rvggt batch`: many inputs over one or two processes (jax.distributed on 127.0.0.1,
both started and stopped by the test): a bad input is recorded and the rest go on, a
re-run skips what finished, two processes give the single process's results, and a
killed process leaves only complete outputs behind."""

import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from process_runs import Run, free_port, process_flags

from rvggt_jax.cli import main
from rvggt_jax.files import TEMPORARY_SUFFIX
from rvggt_jax.testing import write_images

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("batch_inputs")
    good = [write_images(root / f"clip{i}", 4 + i, seed=i) for i in range(3)]
    (root / "empty").mkdir()
    return good, root / "empty"


def _batch(args, log: Path):
    """`rvggt batch args` as a process of its own, its output going to `log`."""
    return Run(["-m", "rvggt_jax.cli", "batch", *args], log)


def _poses(out: Path) -> list:
    return [c["pose_enc"] for c in json.loads((out / "cameras.json").read_text())["frames"]]


def test_batch_one_process_then_two_give_the_same_results(inputs, weights, tmp_path):
    good, empty = inputs
    common = weights  # the canonical run (conftest)
    one = tmp_path / "one"
    # One process: this one (only the two-process run needs processes of its own).
    assert main(["batch", *map(str, good), str(empty), *common, "--out", str(one)]) == 1  # one input failed
    summary = json.loads((one / "batch.json").read_text())
    assert (summary["done"], summary["failed"]) == (3, 1), summary
    bad = next(r for r in summary["inputs"] if r["status"] == "failed")
    assert bad["input"] == str(empty) and "holds no images" in bad["error"]
    # A re-run skips the finished inputs.
    main(["batch", *map(str, good), str(empty), *common, "--out", str(one)])
    again = json.loads((one / "batch.json").read_text())
    assert (again["skipped"], again["failed"]) == (3, 1), again
    for row in again["inputs"]:  # a skipped input keeps the time it took when it ran
        if row["status"].startswith("skipped"):
            took = json.loads((Path(row["output"]) / "run.json").read_text())["timings"]["total_s"]
            assert row["seconds"] == round(took, 3) > 0

    two = tmp_path / "two"
    port = free_port()
    procs = [
        _batch(
            [*map(str, good), str(empty), *common, "--out", two] + [*process_flags(port, 2, i), "--timeout", "120"],
            tmp_path / f"process-{i}.log",
        )
        for i in range(2)
    ]
    logs = [pr.communicate(timeout=600)[0] for pr in procs]
    assert [pr.returncode for pr in procs] == [1, 0] or [pr.returncode for pr in procs] == [1, 1], logs
    assert (two / "batch.json").is_file(), logs
    merged = json.loads((two / "batch.json").read_text())
    assert merged["processes"] == 2 and (merged["done"], merged["failed"]) == (3, 1), merged
    assert {r["process"] for r in merged["inputs"]} == {0, 1}  # the work was split
    for clip in good:
        np.testing.assert_array_equal(_poses(two / clip.name), _poses(one / clip.name))


def test_a_killed_process_leaves_only_complete_outputs(inputs, weights, tmp_path):
    good, _ = inputs
    out = tmp_path / "o"
    p = _batch([*map(str, good), *weights, "--out", out], tmp_path / "batch.log")
    deadline = time.time() + 300
    while time.time() < deadline and not (out / good[0].name / "run.json").exists():
        time.sleep(0.05)
    while time.time() < deadline:  # wait for the first input to finish, then kill mid-way
        try:
            if json.loads((out / good[0].name / "run.json").read_text()).get("status") == "done":
                break
        except (OSError, ValueError):
            pass
        time.sleep(0.05)
    os.kill(p.pid, signal.SIGKILL)
    assert p.wait(timeout=30) == -signal.SIGKILL  # killed, not finished
    for folder in out.iterdir():
        assert not [f.name for f in folder.rglob("*") if f.name.endswith(TEMPORARY_SUFFIX)], folder
        record = json.loads((folder / "run.json").read_text()) if (folder / "run.json").exists() else {}
        if record.get("status") == "done":  # a finished input: every file it lists is there, whole
            for rel in record["written"]:
                assert (folder / rel).is_file() and (folder / rel).stat().st_size > 0, rel
    first = json.loads((out / good[0].name / "run.json").read_text())
    assert first["status"] == "done"

    def done(clip):
        record = out / clip.name / "run.json"
        return record.exists() and json.loads(record.read_text()).get("status") == "done"

    assert not all(done(clip) for clip in good[1:])  # the kill landed mid-batch


def test_output_folders_are_named_after_the_inputs_without_a_videos_extension(tmp_path):
    from rvggt_jax.app import UserError
    from rvggt_jax.app.batch import output_names

    for name in ("a/clip2.mp4", "b/clip.mp4", "c/clip.mov", "d/clip.mp4"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_bytes(b"")
    (tmp_path / "shots").mkdir()
    specs = [str(tmp_path / n) for n in ("a/clip2.mp4", "b/clip.mp4", "c/clip.mov", "shots")]
    assert list(output_names(specs).values()) == ["clip2", "clip.mp4", "clip.mov", "shots"]
    with pytest.raises(UserError, match="share an output folder: \\['clip.mp4'\\]"):
        output_names([str(tmp_path / "b/clip.mp4"), str(tmp_path / "d/clip.mp4")])


def test_a_rerun_finds_each_finished_input_whatever_its_folder_is_named_now(tmp_path):
    """Adding clip.mov to a batch that finished clip.mp4 renames clip.mp4's folder (clip/
    would be shared): the re-run still finds clip.mp4's finished run in clip/ and skips it."""
    from rvggt_jax.app.batch import run_share

    (tmp_path / "in").mkdir()
    mp4, mov = tmp_path / "in" / "clip.mp4", tmp_path / "in" / "clip.mov"
    mp4.write_bytes(b"")
    mov.write_bytes(b"")
    out, made = tmp_path / "out", []

    def reconstruct_one(spec, out_dir):
        made.append((spec, out_dir.name))
        out_dir.mkdir(parents=True)
        record = {"status": "done", "frames": 3, "settings": {"input": spec}, "timings": {"total_s": 1.5}}
        (out_dir / "run.json").write_text(json.dumps(record))
        return record

    run_share([str(mp4)], out, 0, 1, reconstruct_one, log=lambda m: None)
    assert made == [(str(mp4), "clip")]
    statuses = run_share([str(mov), str(mp4)], out, 0, 1, reconstruct_one, log=lambda m: None)
    assert made[1:] == [(str(mov), "clip.mov")]  # only the new input ran
    skipped = next(s for s in statuses if s["input"] == str(mp4))
    assert skipped["status"].startswith("skipped") and skipped["output"] == str(out / "clip")
    assert skipped["seconds"] == 1.5


def test_a_folder_and_a_video_of_one_stem_each_get_their_own_run(tmp_path):
    """A folder clip/ and a video clip.avi: the video keeps its extension (clip.avi/) and is
    reconstructed, not taken for the folder's finished run."""
    from rvggt_jax.app.batch import run_share

    (tmp_path / "in" / "clip").mkdir(parents=True)
    (tmp_path / "in" / "clip.avi").write_bytes(b"")
    made = []

    def reconstruct_one(spec, out_dir):
        made.append(out_dir.name)
        out_dir.mkdir(parents=True)
        record = {
            "status": "done",
            "frames": 1,
            "settings": {"input": spec, "inputs": specs},
            "timings": {"total_s": 1},
        }
        (out_dir / "run.json").write_text(json.dumps(record))
        return record

    specs = [str(tmp_path / "in" / "clip"), str(tmp_path / "in" / "clip.avi")]
    statuses = run_share(specs, tmp_path / "out", 0, 1, reconstruct_one, log=lambda m: None)
    assert sorted(made) == ["clip", "clip.avi"] and all(s["status"] == "done" for s in statuses)
