"""Files in, files out (issue 36), one mechanism a kind: every read is an input (an
implied one too), every write is checked before any compute (the path as the kernel
resolves it, the target's kind, the name's length, the folder's access), --overwrite
removes exactly what a previous run.json lists, every ending signal ends the run the same
clean way, and a state continues into its own file.

Each case checks the exit code, one line, and that nothing outside --out or among the
inputs changed (`snapshot`)."""

import errno
import json
import os
import signal
import stat
from pathlib import Path

import pytest
from conftest import CANONICAL_RUN
from test_output_contract import flags, refused, rvggt, snapshot

from rvggt_jax import files, output_folder
from rvggt_jax.cli import main
from rvggt_jax.testing import write_images


def _record(out: Path) -> dict:
    return json.loads((out / "run.json").read_text())


def _held(out: Path) -> set[str]:
    return {p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file() or p.is_symlink()}


# ---- writes: checked before any compute -------------------------------------------------


def test_a_link_then_dotdot_is_resolved_as_the_kernel_does(world, capsys):
    """`--save-state out/lnk/../st.npz` with out/lnk -> elsewhere/sub: the kernel writes
    elsewhere/st.npz, through a link inside --out; refused before any compute."""
    out, elsewhere = world / "out", world / "elsewhere"
    (elsewhere / "sub").mkdir(parents=True)
    out.mkdir()
    (out / "lnk").symlink_to(elsewhere / "sub")
    before = snapshot(world)
    code, err = rvggt(world, capsys, "--out", str(out), "--save-state", str(out / "lnk" / ".." / "st.npz"))
    refused(code, err, "symbolic link")
    assert snapshot(world) == before  # (elsewhere/ is inside the snapshot: no st.npz there)


def test_walk_as_kernel_follows_links_before_dotdot(tmp_path):
    (tmp_path / "a" / "b").mkdir(parents=True)
    (tmp_path / "l").symlink_to(tmp_path / "a" / "b")
    seen = []
    walked = output_folder.walk_as_kernel(tmp_path / "l" / ".." / "x", lambda link, _: seen.append(link))
    assert walked == tmp_path / "a" / "x" and seen == [tmp_path / "l"]
    assert str(walked) != os.path.abspath(tmp_path / "l" / ".." / "x")  # not the textual collapse (tmp/x)


def _fifo(path: Path) -> Path:
    os.mkfifo(path)
    return path


def _device(path: Path) -> Path:
    try:
        os.mknod(path, stat.S_IFCHR | 0o666, os.makedev(1, 3))  # /dev/null's numbers
    except PermissionError:
        pytest.skip("no rights to make a device node here")
    return path


@pytest.mark.parametrize("kind", ["fifo", "device", "folder"])
def test_a_named_output_that_is_no_regular_file_is_refused_before_any_compute(kind, world, capsys):
    target = world / "target"
    {"fifo": _fifo, "device": _device, "folder": Path.mkdir}[kind](target)
    before = snapshot(world)
    code, err = rvggt(world, capsys, "--out", str(world / "out"), "--save-state", str(target))
    refused(code, err, str(target))
    assert snapshot(world) == before  # (the snapshot holds each entry's type: the target is still a FIFO, ...)


def test_a_fifo_where_the_run_writes_in_out_is_refused_before_any_compute(world, capsys):
    out = world / "out"
    assert rvggt(world, capsys, "--out", str(out), "--max-frames", "2")[0] == 0
    (out / "depth" / "000001.png").unlink()
    _fifo(out / "depth" / "000001.png")
    before = snapshot(world)
    code, err = rvggt(world, capsys, "--out", str(out), "--overwrite")
    refused(code, err, "depth/000001.png", "FIFO")
    assert snapshot(world) == before


@pytest.mark.parametrize("where", ["a-folder", "out-itself"])
def test_a_rerun_recording_on_a_folder_is_refused_before_any_compute(where, world, capsys):
    pytest.importorskip("rerun")
    out = world / "out"
    target = world / "rec.rrd" if where == "a-folder" else out
    target.mkdir()
    before = snapshot(world)
    code, err = rvggt(world, capsys, "--out", str(out), "--rerun", str(target))
    assert code == 2 and len(err) == 1 and "folder" in err[0], err
    assert snapshot(world) == before


def test_a_rerun_recording_that_cannot_be_finished_is_one_line_a_failed_record_and_no_partial(
    world, capsys, monkeypatch
):
    """The SDK's failure to write the rest (a full disk) at the end of the run."""
    pytest.importorskip("rerun")
    from rvggt_jax.app import rerun_log

    real_close = rerun_log.RerunLog.close

    def full_disk(self, keep=True):
        def flush(*a, **k):
            raise OSError(errno.ENOSPC, "No space left on device")

        self.rec.flush = flush
        real_close(self, keep)

    monkeypatch.setattr(rerun_log.RerunLog, "close", full_disk)
    out = world / "out"
    code, err = rvggt(world, capsys, "--out", str(out), "--rerun", str(world / "rec.rrd"), "--max-frames", "2")
    refused(code, [line for line in err if not line.startswith("warning: ")], "--rerun", "No space left")
    record = _record(out)
    assert record["status"] == "failed" and "No space left" in record["reason"]
    assert not list(world.glob("*rec.rrd*")), list(world.iterdir())  # neither the file nor a temporary
    assert set(record["written"]) == _held(out)


def test_names_at_the_filesystems_limit_work_with_their_temporaries(world, capsys):
    """A 250-byte --save-state name and 245-byte image names are legal: each temporary's
    name is cut to fit NAME_MAX, the final names are the given ones."""
    long_images = world / "long"
    long_images.mkdir()
    for i, image in enumerate(sorted((world / "inputs" / "imgs").iterdir())[:2]):
        os.link(image, long_images / (f"{i}" + "x" * 240 + ".png"))  # 245 bytes
    state = world / ("s" * 246 + ".npz")  # 250 bytes
    code = main(
        ["reconstruct", str(long_images), *flags(world), "--size", "70", "--top-k", "2", "--capacity", "6"]
        + ["--chunk", "2", "--out", str(world / "out"), "--save-state", str(state)]
    )
    assert code == 0
    assert state.is_file() and not [p for p in world.iterdir() if p.name.endswith(files.TEMPORARY_SUFFIX)]
    assert len([p for p in (world / "out").rglob("*x" * 20 + "*.png")]) == 2


def test_a_name_past_the_limit_is_refused_before_any_compute(world, capsys):
    before = snapshot(world)
    code, err = rvggt(world, capsys, "--out", str(world / "out"), "--save-state", str(world / ("s" * 256)))
    refused(code, err, "longer than")
    assert snapshot(world) == before


def test_an_image_name_too_long_for_its_export_is_refused_before_any_compute(world, capsys):
    """A 253-byte .jpg name is legal, and its export name in the images folder is the same
    length; an escaped name can grow past NAME_MAX: checked up front."""
    from rvggt_jax.app.exports import colmap_image_name

    name = "y" * 251 + ".jpg"
    assert len(colmap_image_name(name)) <= 255  # the same length: works
    images = world / "imgs_long"
    images.mkdir()
    first = sorted((world / "inputs" / "imgs").iterdir())[0]
    os.link(first, images / ("%" * 240 + ".png"))  # escaped ("%" -> "%25") past 255 bytes
    before = snapshot(world)
    code = main(["reconstruct", str(images), *flags(world), "--size", "70", "--out", str(world / "out")])
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    refused(code, err, "longer than")
    assert snapshot(world) == before


def test_two_frames_on_one_export_name_are_refused_before_any_compute(world, capsys):
    """a.jpg and a.png would both be images/a.png (one would overwrite the other, and the
    COLMAP model would hold two poses for one image)."""
    import cv2
    import numpy as np

    images = world / "twins"
    images.mkdir()
    for suffix in (".jpg", ".png"):
        cv2.imwrite(str(images / f"a{suffix}"), np.full((56, 70, 3), 128, np.uint8))
    before = snapshot(world)
    code = main(["reconstruct", str(images), *flags(world), "--size", "70", "--out", str(world / "out")])
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    refused(code, err, "a.jpg", "a.png", "both")
    assert snapshot(world) == before


# ---- reads: every file read is an input, implied ones too -----------------------------------


def test_an_implied_input_is_never_written_over(world, capsys):
    """--intrinsics-file model/cameras.txt reads model/images.txt beside it (the cameras'
    image names): a --save-state on that file is refused, before any compute."""
    model = world / "model"
    model.mkdir()
    (model / "cameras.txt").write_text("1 PINHOLE 70 56 60 60 35 28\n2 PINHOLE 70 56 61 61 35 28\n")
    names = sorted(p.name for p in (world / "inputs" / "imgs").iterdir())
    lines = [f"{i + 1} 1 0 0 0 0 0 0 {1 + i % 2} {n}\n\n" for i, n in enumerate(names)]
    (model / "images.txt").write_text("".join(lines))
    before = snapshot(world)
    code, err = rvggt(
        world, capsys, "--out", str(world / "out"), "--intrinsics-file", str(model / "cameras.txt"),
        "--save-state", str(model / "images.txt"),
    )  # fmt: skip
    refused(code, err, "input")
    assert snapshot(world) == before


# ---- --overwrite: exactly what the previous run.json lists ------------------------------------


def test_overwrite_never_removes_a_file_it_did_not_write(world, capsys):
    out = world / "out"
    assert rvggt(world, capsys, "--out", str(out))[0] == 0
    assert (out / "depth" / "000003.png").is_file()
    images = next(f for f in ("images", "colmap/images") if (out / f).is_dir())
    yours = {"depth/000000_gt.png": b"gt", "colmap/notes.txt": b"notes", f"{images}/extra_view.png": b"view"}
    yours["notes.txt"] = b"mine"  # beside run.json, at the folder's root
    for name, data in yours.items():
        (out / name).write_bytes(data)
    code, err = rvggt(world, capsys, "--out", str(out), "--overwrite", "--max-frames", "2")
    assert code == 0, err
    assert all((out / name).read_bytes() == data for name, data in yours.items())
    record = _record(out)
    assert record["status"] == "done"
    assert not set(yours) & set(record["written"]) and not (out / "depth" / "000003.png").exists()
    assert set(record["written"]) == _held(out) - set(yours)


@pytest.mark.parametrize(
    "damage",
    [
        {"written": None},
        {"written": ["../inputs/imgs/img_000.png"]},
        {"written": ["/etc/hostname"]},
        {"previous": [3]},
        {"journal": "../x"},
        [],
        "text",
    ],
    ids=["null", "outside", "absolute", "not-a-name", "journal-outside", "a-list", "a-string"],
)
def test_a_damaged_or_forged_run_json_removes_nothing(damage, world, capsys):
    out = world / "out"
    assert rvggt(world, capsys, "--out", str(out), "--max-frames", "2")[0] == 0
    record = _record(out)
    forged = {**record, **damage} if isinstance(damage, dict) else damage
    (out / "run.json").write_text(json.dumps(forged))
    before = snapshot(world)
    code, err = rvggt(world, capsys, "--out", str(out), "--overwrite")
    refused(code, err, "run.json", "nothing was removed")
    assert snapshot(world) == before


def test_a_batch_over_a_damaged_run_json_fails_that_input_in_one_line(world, capsys):
    out = world / "bo"
    code = main(["batch", str(world / "inputs" / "imgs"), *flags(world), "--size", "70", "--out", str(out)])
    assert code == 0
    (out / "imgs" / "run.json").write_text("[]")
    before = snapshot(world)
    code = main(["batch", str(world / "inputs" / "imgs"), *flags(world), "--size", "70", "--out", str(out)])
    assert code == 1 and "Traceback" not in capsys.readouterr().err
    batch = json.loads((out / "batch.json").read_text())
    assert batch["failed"] == 1 and "run.json" in batch["inputs"][0]["error"]
    after = snapshot(world)
    assert {k: v for k, v in after.items() if "batch" not in k} == {k: v for k, v in before.items() if "batch" not in k}


# ---- signals ------------------------------------------------------------------------------


@pytest.mark.usefixtures("signals_at_their_defaults")
@pytest.mark.parametrize("name", ["SIGTERM", "SIGHUP", "SIGQUIT", "SIGUSR1", "SIGUSR2", "SIGXCPU"])
def test_every_ending_signal_ends_the_run_the_same_clean_way(name, world, capsys, monkeypatch):
    """Delivered while frame 1's outputs are written: the chunk in flight finishes, the
    frames so far are exported, run.json says so, and the exit code is 128 + its number."""
    from rvggt_jax.app import sinks

    signum = getattr(signal, name)
    real = sinks.DepthSink.add

    def add(self, frame):
        real(self, frame)
        if frame.number == 1:
            signal.raise_signal(signum)

    monkeypatch.setattr(sinks.DepthSink, "add", add)
    out, images = world / "out", write_images(world / "eight", 8)
    code = main(["reconstruct", str(images), *flags(world), "--size", "70", *CANONICAL_RUN, "--out", str(out)])
    assert code == 128 + signum, capsys.readouterr().err
    record = _record(out)
    assert record["status"] == "interrupted" and record["signal"] == name
    assert record["frames"] < 8 and record["interrupted_after_frame"] == record["frames"] - 1  # stopped early
    assert set(record["written"]) == _held(out)
    assert signal.getsignal(signum) in (signal.SIG_DFL, signal.default_int_handler)  # given back


@pytest.mark.usefixtures("signals_at_their_defaults")
def test_a_second_signal_during_the_export_leaves_written_exact(world, capsys, monkeypatch):
    """Two SIGTERMs between the COLMAP model's files: the export stops where it is, and
    run.json lists exactly the files the folder holds (each recorded as it is committed)."""
    from rvggt_jax import files as files_module

    real = files_module._commit
    hits = []

    def commit(tmp, path):
        real(tmp, path)
        if Path(path).name.startswith("cameras.") and "sparse" in str(path):
            hits.append(path)
            signal.raise_signal(signal.SIGTERM)
            signal.raise_signal(signal.SIGTERM)

    monkeypatch.setattr(files_module, "_commit", commit)
    out = world / "out"
    code, err = rvggt(world, capsys, "--out", str(out))
    assert hits and code == 128 + signal.SIGTERM, err
    record = _record(out)
    assert record["status"] == "interrupted"
    assert set(record["written"]) == _held(out)
    assert any("sparse/0/cameras." in w for w in record["written"])


# ---- a state continued into its own file ---------------------------------------------------


def test_resume_into_the_same_state_file_works(world, capsys):
    state, whole = world / "s.npz", world / "whole.npz"
    assert rvggt(world, capsys, "--out", str(world / "a"), "--max-frames", "2", "--save-state", str(state))[0] == 0
    first = state.stat().st_ino
    code, err = rvggt(world, capsys, "--out", str(world / "b"), "--resume", str(state), "--save-state", str(state))
    assert code == 0, err
    assert rvggt(world, capsys, "--out", str(world / "c"), "--save-state", str(whole))[0] == 0
    assert state.stat().st_ino != first  # replaced by a rename, never written through
    import numpy as np

    with np.load(state) as continued, np.load(whole) as straight:
        assert sorted(continued.files) == sorted(straight.files)
        for key in continued.files:
            if key != "__meta__":
                assert np.array_equal(continued[key], straight[key]), key


# ---- a probe's cases (each failed before its fix) -------------------------------------------


def test_a_file_of_yours_under_a_name_the_run_writes_is_refused_before_any_compute(world, capsys):
    """depth/000007.png that no run listed, in a folder a longer rerun writes into: refused
    before any compute (never replaced); one in images/ is refused at its write, unreplaced."""
    out = world / "out"
    assert rvggt(world, capsys, "--out", str(out), "--max-frames", "2")[0] == 0
    (out / "depth" / "000007.png").write_bytes(b"MY_GT")
    before = snapshot(world)
    code, err = rvggt(world, capsys, "--out", str(out), "--overwrite")
    refused(code, err, "depth/000007.png", "no run of ours wrote")
    assert snapshot(world) == before
    (out / "depth" / "000007.png").unlink()
    (out / "images" / "img_003.png").write_bytes(b"MY_IMG")
    code, err = rvggt(world, capsys, "--out", str(out), "--overwrite")
    assert code == 2 and "no run of ours wrote it" in err[-1], err
    assert (out / "images" / "img_003.png").read_bytes() == b"MY_IMG" and _record(out)["status"] == "failed"


@pytest.mark.parametrize("entry", [".", "depth/.", "depth//x"])
def test_a_dot_or_empty_part_in_run_json_is_one_line(entry, world, capsys):
    out = world / "out"
    assert rvggt(world, capsys, "--out", str(out), "--max-frames", "2")[0] == 0
    record = _record(out)
    (out / "run.json").write_text(json.dumps({**record, "written": [*record["written"], entry]}))
    before = snapshot(world)
    code, err = rvggt(world, capsys, "--out", str(out), "--overwrite")
    refused(code, err, "nothing was removed")
    assert snapshot(world) == before


def test_a_folder_on_an_output_file_name_is_refused_before_any_compute(world, capsys):
    out = world / "out"
    assert rvggt(world, capsys, "--out", str(out), "--max-frames", "2")[0] == 0
    (out / "points.ply").unlink()
    (out / "points.ply").mkdir()
    before = snapshot(world)
    code, err = rvggt(world, capsys, "--out", str(out), "--overwrite")
    refused(code, err, "points.ply", "folder")
    assert snapshot(world) == before


def test_a_link_named_as_an_output_must_stand_for_a_file(world, capsys):
    (world / "dd").mkdir()
    (world / "ldir").symlink_to(world / "dd")
    before = snapshot(world)
    code, err = rvggt(world, capsys, "--out", str(world / "out"), "--save-state", str(world / "ldir"))
    refused(code, err, "folder")
    assert snapshot(world) == before


def test_a_batch_into_a_folder_a_run_holds_is_refused(world, capsys):
    out = world / "held"
    holder = output_folder.OutputFolder(out)
    holder.lock()  # as a running `rvggt reconstruct` holds it
    try:
        code = main(["batch", str(world / "inputs" / "imgs"), *flags(world), "--size", "70", "--out", str(out)])
        err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
        refused(code, err, "in use")
        assert list(out.iterdir()) == []
    finally:
        holder.unlock()


def test_a_forged_frame_count_in_a_state_is_refused(world, capsys):
    import numpy as np

    state = world / "s.npz"
    assert rvggt(world, capsys, "--out", str(world / "a"), "--max-frames", "2", "--save-state", str(state))[0] == 0
    with np.load(state) as saved:
        arrays = {k: saved[k] for k in saved.files}
    key = next(k for k in arrays if k.endswith("num_frames"))
    arrays[key] = np.array(-3, arrays[key].dtype)
    np.savez(state, **arrays)
    code, err = rvggt(world, capsys, "--out", str(world / "b"), "--resume", str(state))
    refused(code, err, "damaged state")


def test_a_malformed_flag_is_one_line(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["reconstruct", "x", "--top-k", "abc"])
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert exit_.value.code == 2 and len(err) == 1 and err[0].startswith("error: "), err


def test_a_closed_stderr_costs_only_the_progress_line(world, capsys, monkeypatch):
    import sys

    monkeypatch.setattr(sys, "stderr", None)
    code = main(
        ["reconstruct", str(world / "inputs" / "imgs"), *flags(world), "--size", "70", *CANONICAL_RUN]
        + ["--out", str(world / "out"), "--max-frames", "2"]
    )
    assert code == 0 and _record(world / "out")["status"] == "done"
