"""The contract with the user's files, kind by kind (issue 22): inputs are never written
over whatever their spelling or link, a refused run keeps the previous outputs bit for
bit, nothing is written through a symlink or outside --out, one run a folder at a time,
every way out finishes run.json, nothing is lost silently, the viewer never hangs, a
path is a path, and advice names real flags.

Every case checks: the exit code, one line on stderr, no traceback, nothing outside
--out created or changed, the inputs unchanged by hash, and run.json finished."""

import dataclasses
import errno
import hashlib
import json
import os
import re
import shutil
import signal
import stat
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from conftest import CANONICAL_RUN

from rvggt_jax.cli import main
from rvggt_jax.testing import write_images


def snapshot(root: Path) -> dict[str, str]:
    """Every path under `root` -> the hash of its bytes, 'dir', or its link target."""
    out = {}
    for p in sorted(root.rglob("*")):
        key = str(p.relative_to(root))
        if p.is_symlink():
            out[key] = "-> " + os.readlink(p)
        elif p.is_dir():
            out[key] = "dir"
        elif not p.is_file():  # a FIFO or a device: its kind (reading one would block or never end)
            out[key] = f"mode {stat.S_IFMT(p.lstat().st_mode):o}"
        else:
            out[key] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def flags(world: Path) -> list[str]:
    i = world / "inputs"
    return ["--weights", str(i / "tiny_checkpoint.safetensors"), "--config", str(i / "tiny_config.json")]


def rvggt(world, capsys, *args) -> tuple[int, list[str]]:
    """`rvggt reconstruct` in-process: (exit code, stderr's non-empty lines)."""
    code = main(["reconstruct", str(world / "inputs" / "imgs"), *flags(world), "--size", "70", *CANONICAL_RUN, *args])
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip() and not line.startswith("frames ")]
    return code, err


def refused(code: int, err: list[str], *words: str) -> None:
    assert code == 2, err
    assert len(err) == 1 and err[0].startswith("error: ") and "Traceback" not in err[0], err
    for w in words:
        assert w in err[0], err


# ---- inputs by identity --------------------------------------------------------------


@pytest.mark.parametrize("spelling", ["same", "dotdot", "hardlink"])
def test_convert_never_writes_over_its_checkpoint(spelling, world, capsys):
    src = world / "inputs" / "tiny_checkpoint.pth"
    (world / "inputs" / "sub").mkdir()
    dst = {"same": src, "dotdot": world / "inputs" / "sub" / ".." / src.name, "hardlink": world / "link.pth"}[spelling]
    if spelling == "hardlink":
        os.link(src, dst)
    before = snapshot(world)
    config = world / "inputs" / "tiny_config.json"
    code = main(["convert", str(src), str(dst), "--config", str(config), "--overwrite", "--quiet"])
    refused(code, [line for line in capsys.readouterr().err.splitlines() if line.strip()], "is an input")
    assert snapshot(world) == before


@pytest.mark.parametrize("target", ["weights", "config", "weights-hardlink", "input-image", "intrinsics-file"])
def test_no_output_is_ever_written_over_an_input(target, world, capsys):
    i = world / "inputs"
    os.link(i / "tiny_checkpoint.safetensors", world / "hard.safetensors")
    (i / "k.json").write_text('{"fx": 80, "fy": 80, "cx": 35, "cy": 28}')
    path = {
        "weights": i / "tiny_checkpoint.safetensors",
        "config": i / "sub" / ".." / "tiny_config.json",
        "weights-hardlink": world / "hard.safetensors",
        "input-image": i / "imgs" / "img_000.png",
        "intrinsics-file": i / "k.json",
    }[target]
    (i / "sub").mkdir()
    before = snapshot(world)
    known = ["--intrinsics-file", str(i / "k.json")]
    code, err = rvggt(world, capsys, "--out", str(world / "out"), *known, "--save-state", str(path), "--overwrite")
    refused(code, err, "is an input")
    after = snapshot(world)
    assert {k: v for k, v in after.items() if not k.startswith("out")} == before


# ---- validate first, destroy last ----------------------------------------------------


@pytest.mark.parametrize(
    "bad",
    [
        ["--top-k", "0"],
        ["--size", "71"],
        ["--resume", "missing.npz"],
        ["--conf", "200"],
        ["--save-state", "/no/such/folder/s.npz"],
        ["--capacity", "1"],
    ],
)
def test_a_refused_overwrite_keeps_the_previous_outputs_bit_for_bit(bad, world, capsys):
    out = world / "out"
    code, err = rvggt(world, capsys, "--out", str(out), "--max-frames", "3")
    assert code == 0, err
    before = snapshot(world)
    code, err = rvggt(world, capsys, "--out", str(out), "--overwrite", *bad)
    refused(code, err)
    assert snapshot(world) == before


# ---- no write through a symlink, nothing outside --out --------------------------------


@pytest.mark.parametrize("link", ["depth", "points.ply"])
def test_a_symlink_planted_in_out_is_never_followed(link, world, capsys):
    out, elsewhere = world / "out", world / "elsewhere"
    out.mkdir()
    elsewhere.mkdir()
    (elsewhere / "000000.png").write_bytes(b"not yours")
    (elsewhere / "points.ply").write_bytes(b"not yours either")
    written = ["depth/000000.png"] if link == "depth" else ["points.ply"]
    (out / "run.json").write_text(json.dumps({"status": "done", "written": written, "owned": ["depth"]}))
    (out / link).symlink_to(elsewhere if link == "depth" else elsewhere / "points.ply")
    before = snapshot(world)
    code, err = rvggt(world, capsys, "--out", str(out), "--overwrite")
    refused(code, err, "symbolic link")
    assert snapshot(world) == before


# ---- one run a folder at a time --------------------------------------------------------


@pytest.mark.slow
def test_a_second_run_on_a_folder_in_use_is_refused_with_the_holders_pid(world, reference_dir):
    write_images(world / "long", 40)
    out = world / "out"
    common = [*flags(world), "--size", "70", *CANONICAL_RUN, "--out", str(out)]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    first = subprocess.Popen(
        [sys.executable, "-m", "rvggt_jax.cli", "reconstruct", str(world / "long"), *common],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    streaming = threading.Event()
    lines = []

    def read():
        for line in first.stdout:
            lines.append(line)
            if "frames/s" in line:
                streaming.set()

    threading.Thread(target=read, daemon=True).start()
    assert streaming.wait(240), "".join(lines)[-2000:]
    first.send_signal(signal.SIGSTOP)  # frozen mid-stream, holding its lock, while the second one tries
    try:
        second = subprocess.run(
            [sys.executable, "-m", "rvggt_jax.cli", "reconstruct", str(world / "inputs" / "imgs"), *common]
            + ["--overwrite"],
            capture_output=True,
            text=True,
            timeout=240,
        )
    finally:
        first.send_signal(signal.SIGCONT)
    err = [line for line in second.stderr.splitlines() if line.strip()]
    refused(second.returncode, err, "in use by another rvggt run", f"pid {first.pid}")
    assert first.wait(timeout=300) == 0, "".join(lines)[-2000:]
    record = json.loads((out / "run.json").read_text())
    assert record["status"] == "done" and record["frames"] == 40
    assert all((out / w).exists() for w in record["written"])


# ---- every exit path finishes run.json -------------------------------------------------


def test_a_full_disk_is_one_line_and_a_failed_run_json(world, capsys, monkeypatch):
    from rvggt_jax.app import sinks

    calls = []
    real = sinks.atomic_write  # the per-frame files' writer

    def full_disk(path, data, *a, **k):
        calls.append(path)
        if len(calls) == 3:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, data, *a, **k)

    monkeypatch.setattr(sinks, "atomic_write", full_disk)
    out = world / "out"
    before = {k: v for k, v in snapshot(world).items() if not k.startswith("out")}
    code, err = rvggt(world, capsys, "--out", str(out))
    refused(code, err, "no space left")
    record = json.loads((out / "run.json").read_text())
    assert record["status"] == "failed" and "no space left" in record["reason"]
    assert record["frames_streamed"] >= 1
    assert {k: v for k, v in snapshot(world).items() if not k.startswith("out")} == before


def test_a_bug_of_ours_is_one_line_exit_1_and_a_failed_run_json(world, capsys, monkeypatch):
    from rvggt_jax.app import exports

    monkeypatch.setattr(exports, "ply_bytes", lambda *a: 1 / 0)
    out = world / "out"
    code, err = rvggt(world, capsys, "--out", str(out))
    assert code == 1 and len(err) == 1 and "internal error" in err[0] and "ZeroDivisionError" in err[0], err
    record = json.loads((out / "run.json").read_text())
    assert record["status"] == "failed" and record["traceback"]


@pytest.mark.slow
def test_an_unreadable_frame_mid_folder_fails_the_record(world, capsys):
    (world / "inputs" / "imgs" / "img_002.png").write_bytes(b"\x89PNG damaged")
    out = world / "out"
    code, err = rvggt(world, capsys, "--out", str(out))
    refused(code, err, "img_002.png")
    record = json.loads((out / "run.json").read_text())
    assert record["status"] == "failed" and "img_002.png" in record["reason"]
    assert all((out / w).exists() for w in record["written"])


# ---- no silent loss --------------------------------------------------------------------


def test_a_video_that_stops_decoding_early_says_so(world, capsys):
    import cv2
    import numpy as np

    from rvggt_jax.app.frames import FileSource

    video = world / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (70, 56))
    rng = np.random.default_rng(0)
    for _ in range(20):
        writer.write(rng.integers(0, 255, (56, 70, 3), dtype=np.uint8))
    writer.release()
    data = video.read_bytes()
    video.write_bytes(data[: len(data) // 3])  # cut in its middle: the header still says 20 frames
    source = FileSource(str(video), target_width=70)
    if source.frame_count != 20:
        pytest.skip("this OpenCV does not report the container's frame count of a cut file")
    frames = list(source)
    warning = capsys.readouterr().err
    assert len(frames) < 20 and source.frames_decoded == len(frames)
    assert f"stopped decoding after {len(frames)} of its 20 frames" in warning
    strict = FileSource(str(video), target_width=70, strict=True)
    from rvggt_jax.app import UserError

    with pytest.raises(UserError, match="--strict"):
        list(strict)


# ---- a path is a path; the viewer never hangs; advice names real flags -----------------


def test_an_existing_path_is_never_taken_for_a_camera(tmp_path, monkeypatch):
    from rvggt_jax.app.frames import is_live

    monkeypatch.chdir(tmp_path)
    assert is_live("2024") and is_live("camera:0") and is_live("/dev/video0")
    (tmp_path / "2024").mkdir()
    (tmp_path / "0").write_bytes(b"")
    assert not is_live("2024") and not is_live("0") and is_live("camera:0")


@pytest.mark.slow
@pytest.mark.parametrize("port", ["99999", "-1"])
def test_the_viewer_refuses_a_port_it_cannot_use_at_once(port, tmp_path):
    pytest.importorskip("viser")
    from rvggt_jax.testing import small_model  # noqa: F401 - the package imports cleanly

    out = tmp_path / "out"
    out.mkdir()
    (out / "cameras.json").write_text(
        json.dumps(
            {
                "frames": [
                    {
                        "frame": 0,
                        "name": "a",
                        "c2w": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
                        "intrinsics": [[50, 0, 35], [0, 50, 28], [0, 0, 1]],
                        "image_size_hw": [56, 70],
                    }
                ]
            }
        )
    )
    done = subprocess.run(  # a viewer that served instead of refusing would never exit: TimeoutExpired
        [sys.executable, "-m", "rvggt_jax.cli", "view", str(out), "--port", port],
        capture_output=True,
        text=True,
        timeout=120,
    )
    err = [line for line in done.stderr.splitlines() if line.strip()]
    refused(done.returncode, err, "port")


def test_the_viewer_skips_damaged_frames_and_names_them(tmp_path, capsys):
    import numpy as np

    from rvggt_jax.app import UserError
    from rvggt_jax.app.viewer import load_output

    out = tmp_path / "out"
    (out / "depth").mkdir(parents=True)
    cam = {"c2w": np.eye(4).tolist(), "intrinsics": [[50, 0, 35], [0, 50, 28], [0, 0, 1]], "image_size_hw": [56, 70]}
    frames = [{**cam, "frame": 0, "name": "a"}, {**cam, "frame": 1, "name": "b"}, {"frame": "x"}]
    (out / "cameras.json").write_text(json.dumps({"frames": frames}))
    import cv2

    for i in (0, 1):
        cv2.imwrite(str(out / "depth" / f"{i:06d}.png"), np.full((56, 70), 1000, np.uint16))
    np.save(out / "depth" / "000000_conf.npy", np.ones((56, 70), np.float32))
    (out / "depth" / "000001_conf.npy").write_bytes(b"garbage")
    shown = load_output(out, 10_000)
    err = capsys.readouterr().err
    assert len(shown) == 1 and "000001_conf.npy" in err and "frame 2" in err
    (out / "cameras.json").write_text(json.dumps({"frames": {"not": "a list"}}))
    with pytest.raises(UserError, match="damaged"):
        load_output(out, 10_000)


def test_the_viewer_starts_framed_on_the_cloud():
    """A new browser's view looks at the cloud's median along the first finite camera's
    direction, from far enough back to hold its 80 % sphere (viser's default looks at the
    origin from 3 m, where a room of unit scale was a speck); none while nothing is drawable."""
    import numpy as np

    from rvggt_jax.app.viewer import ViewFrame, initial_view

    rng = np.random.default_rng(0)
    wall = np.c_[rng.uniform(-1, 1, (500, 2)), np.full(500, 4.0)].astype(np.float32) + [5, 0, 0]
    c2w = np.hstack([np.eye(3), [[5.0], [0], [0]]])  # at x = 5, looking down +z, y down
    no_camera = ViewFrame(
        wall, np.zeros_like(wall, np.uint8), np.ones(500, np.float32), np.full((3, 4), np.nan), 1, 1, None
    )
    empty = ViewFrame(wall[:0], np.zeros((0, 3), np.uint8), np.zeros(0, np.float32), c2w, 1.0, 1.0, None)
    assert initial_view([no_camera]) is None and initial_view([empty]) is None
    position, look_at, up = initial_view([no_camera, empty, dataclasses.replace(empty, points=wall)])
    np.testing.assert_allclose(look_at, np.median(wall, 0), atol=1e-6)
    np.testing.assert_allclose(up, [0, -1, 0])
    radius = np.percentile(np.linalg.norm(wall - look_at, axis=-1), 80)
    assert position[2] < look_at[2] - radius  # behind the wall's near side, along the camera's +z
    half_height = np.arctan2(radius, look_at[2] - position[2])
    assert half_height < np.deg2rad(75) / 2  # the 80 % sphere fits the default 75-degree view


def test_every_flag_an_error_message_names_exists():
    """Every `--flag` in the messages of the `rvggt` tool and the evaluation scripts is an
    option of one of their commands (a refusal once advised a `--bound` that it does
    not take, as `--bounded`). The parity tool (`rvggt_jax/parity.py`) and the
    evaluation harness define their own flags and are checked against their own help."""
    import contextlib
    import io

    from experiments.eval_pose import main as eval_main
    from experiments.official_runner import main as official_main
    from rvggt_jax.parity import main as parity_main

    def help_flags(run, argv) -> set[str]:
        text = io.StringIO()
        with contextlib.redirect_stdout(text), pytest.raises(SystemExit):
            run(argv)
        return set(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", text.getvalue()))

    known = help_flags(main, ["--help"]) | help_flags(eval_main, ["--help"]) | help_flags(official_main, ["--help"])
    for command in ["reconstruct", "batch", "demo", "view", "convert", "build-kernels", "train"]:
        known |= help_flags(main, [command, "--help"])
    for command in ["stream", "layers", "selection", "spatial", "metrics"]:
        known |= help_flags(parity_main, [command, "--help"])
    root = Path(__file__).resolve().parents[1]
    cli = (root / "rvggt_jax" / "cli.py").read_text()
    known |= set(re.findall(r'deprecated_alias\(\w+, "(--[a-z-]+)"', cli))  # hidden, kept for a release
    mentioned = {}
    for source in root.glob("rvggt_jax/**/*.py"):
        for literal in re.findall(r'"[^"\n]*--[a-z][^"\n]*"', source.read_text()):
            for flag in re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", literal):
                mentioned.setdefault(flag, source.name)
    assert "--capacity" in mentioned and "--bound" in known  # the scan sees the messages and the help
    unknown = {f: where for f, where in mentioned.items() if f not in known}
    assert not unknown, unknown


def test_a_state_resumes_only_with_the_weights_that_made_it(world, capsys):
    out, state = world / "a", world / "s.npz"
    code, err = rvggt(world, capsys, "--out", str(out), "--max-frames", "2", "--save-state", str(state))
    assert code == 0, err
    other = world / "other.safetensors"
    data = bytearray((world / "inputs" / "tiny_checkpoint.safetensors").read_bytes())
    data[-3] ^= 0x40  # one float of the last tensor: same config, other weights
    other.write_bytes(bytes(data))
    i = world / "inputs"
    code = main(
        ["reconstruct", str(i / "imgs"), "--weights", str(other), "--config", str(i / "tiny_config.json")]
        + ["--size", "70", "--top-k", "2", "--out", str(world / "b"), "--resume", str(state)]
    )
    refused(code, [line for line in capsys.readouterr().err.splitlines() if line.strip()], "other weights")


# ---- more of the same kinds (a hostile probe's findings) -------------------------------


def test_the_write_probe_never_opens_a_file_already_there(world, capsys):
    """A hard link planted under the probe's name must not be truncated through."""
    victim = world / "victim.txt"
    victim.write_text("precious")
    out = world / "out"
    out.mkdir()
    os.link(victim, out / ".rvggt-write-test")
    code, err = rvggt(world, capsys, "--out", str(out), "--overwrite", "--attention", "cudnn")
    refused(code, err, "cudnn")
    assert victim.read_text() == "precious"


@pytest.mark.parametrize(
    "case",
    ["glob-image", "image-hardlink", "own-run-json", "own-points", "link-via-resolved-out"],
)
def test_a_named_output_is_never_an_input_an_own_output_or_behind_a_link(case, world, capsys):
    i, out = world / "inputs", world / "out"
    source = str(i / "imgs")
    if case == "glob-image":
        source, target = str(i / "imgs" / "*.png"), i / "imgs" / "img_003.png"
    elif case == "image-hardlink":
        (world / "hl").mkdir()
        os.link(i / "imgs" / "img_002.png", world / "hl" / "frame.png")
        target = world / "hl" / "frame.png"
    elif case in ("own-run-json", "own-points"):
        out.mkdir()
        target = out / ("run.json" if case == "own-run-json" else "points.ply")
    else:  # --out is a link to `real`; `real/lnk` is a link inside it, to a folder outside
        (world / "real").mkdir()
        (world / "elsewhere").mkdir()
        out.symlink_to(world / "real")
        (world / "real" / "lnk").symlink_to(world / "elsewhere")
        target = world / "real" / "lnk" / "st.npz"
    before = {k: v for k, v in snapshot(world).items() if not k.startswith(("out", "real"))}
    code = main(
        ["reconstruct", source, *flags(world), "--size", "70", *CANONICAL_RUN]
        + ["--out", str(out), "--overwrite", "--save-state", str(target)]
    )
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    refused(code, err)
    assert {k: v for k, v in snapshot(world).items() if not k.startswith(("out", "real"))} == before


@pytest.mark.parametrize("planted", ["depth", "points.ply"])
def test_a_dangling_link_on_an_output_name_is_refused_before_any_compute(planted, world, capsys):
    out = world / "out"
    code, err = rvggt(world, capsys, "--out", str(out), "--no-depth", "--max-frames", "2")
    assert code == 0, err
    (out / planted).unlink(missing_ok=True)
    (out / planted).symlink_to(world / "nowhere")
    before = snapshot(world)
    code, err = rvggt(world, capsys, "--out", str(out), "--overwrite")
    refused(code, err, planted)
    assert snapshot(world) == before  # the previous run.json too


def test_a_batch_input_spelled_with_dotdot_stays_inside_out(world, capsys):
    imgs = world / "inputs" / "imgs"
    (imgs / "sub").mkdir()
    (world / "deep").mkdir()
    (world / "deep" / "user.txt").write_text("keep")
    before = {k: v for k, v in snapshot(world).items() if not k.startswith("deep/bo")}
    code = main(
        ["batch", str(imgs / "sub" / ".."), *flags(world), "--size", "70", *CANONICAL_RUN]
        + ["--out", str(world / "deep" / "bo")]
    )
    capsys.readouterr()
    assert code == 0
    assert (world / "deep" / "bo" / "imgs" / "run.json").is_file()
    assert {k: v for k, v in snapshot(world).items() if not k.startswith("deep/bo")} == before


# ---- the kinds a hostile-user probe found (2026-12-20) -----------------------------------


@pytest.mark.parametrize("case", ["the-globs-folder", "in-the-input-folder"])
def test_out_on_a_folder_of_input_frames_is_refused_before_anything_is_made(case, world, capsys):
    """--out may not be the folder a glob reads (the run's PNGs would be the next run's
    frames), nor lie in an image folder given as the input."""
    imgs = world / "inputs" / "imgs"
    source, out = (str(imgs / "*.png"), imgs) if case == "the-globs-folder" else (str(imgs), imgs / "sub")
    before = snapshot(world)
    code = main(
        ["reconstruct", source, *flags(world), "--size", "70", *CANONICAL_RUN, "--out", str(out), "--overwrite"]
    )
    refused(code, [line for line in capsys.readouterr().err.splitlines() if line.strip()], "--out")
    assert snapshot(world) == before  # no folder made


def test_a_glob_run_may_write_beside_and_below_its_frames(world, capsys):
    """A glob is not recursive: --out in the frames' folder and --save-state beside them are fine."""
    imgs = world / "inputs" / "imgs"
    frames = snapshot(imgs)
    code = main(
        ["reconstruct", str(imgs / "*.png"), *flags(world), "--size", "70", *CANONICAL_RUN, "--max-frames", "2"]
        + ["--out", str(imgs / "recon"), "--save-state", str(imgs / "state.npz")]
    )
    assert code == 0, capsys.readouterr().err
    after = snapshot(imgs)
    assert {k: v for k, v in after.items() if k in frames} == frames  # every frame as it was
    assert (imgs / "recon" / "run.json").is_file() and (imgs / "state.npz").is_file()


def test_a_run_refused_once_its_folder_is_locked_leaves_no_folder(world, capsys):
    (world / "not-a-state.npz").write_bytes(b"PK not a saved state")
    before = snapshot(world)
    code, err = rvggt(world, capsys, "--out", str(world / "out"), "--resume", str(world / "not-a-state.npz"))
    refused(code, err)
    assert snapshot(world) == before


@pytest.mark.parametrize("spelling", ["same", "hardlink"])
def test_two_named_outputs_on_one_file_are_refused(spelling, world, capsys):
    (world / "old.npz").write_bytes(b"an earlier state")
    os.link(world / "old.npz", world / "old.rrd")
    state, recording = world / "old.npz", world / ("old.npz" if spelling == "same" else "old.rrd")
    before = snapshot(world)
    code, err = rvggt(world, capsys, "--out", str(world / "out"), "--save-state", str(state), "--rerun", str(recording))
    refused(code, err, "name the same file")
    assert snapshot(world) == before


def test_the_rerun_recording_never_writes_through_a_planted_link(world, capsys):
    pytest.importorskip("rerun")
    victim = world / "victim.txt"
    victim.write_text("precious")
    (world / ".rec.rrd.partial").symlink_to(victim)  # the fixed name an earlier release wrote through
    code, err = rvggt(
        world, capsys, "--out", str(world / "out"), "--rerun", str(world / "rec.rrd"), "--max-frames", "2"
    )
    assert code == 0, err
    assert victim.read_text() == "precious"
    recording = world / "rec.rrd"
    assert recording.is_file() and not recording.is_symlink() and recording.stat().st_size > 0
    assert sorted(p.name for p in world.glob(".rec.rrd*")) == [".rec.rrd.partial"]  # the plant alone: no temporary left


def test_convert_onto_a_folder_is_one_line_and_leaves_no_temporary(world, capsys):
    i, dst = world / "inputs", world / "cdir"
    dst.mkdir()
    before = snapshot(world)
    code = main(
        ["convert", str(i / "tiny_checkpoint.pth"), str(dst), "--config", str(i / "tiny_config.json")]
        + ["--overwrite", "--quiet"]
    )
    refused(code, [line for line in capsys.readouterr().err.splitlines() if line.strip()], str(dst))
    assert snapshot(world) == before  # no .cdir.*.partial beside it


@pytest.mark.parametrize("writer", ["atomic_write", "atomic_open"])
def test_a_write_whose_rename_fails_leaves_no_temporary_and_names_the_file(writer, tmp_path, monkeypatch):
    import errno

    from rvggt_jax import files

    def fails(src, dst):
        raise OSError(errno.EXDEV, "Invalid cross-device link")

    monkeypatch.setattr(files.os, "replace", fails)
    with pytest.raises(OSError, match=f"cannot write {tmp_path / 'out.bin'}: Invalid cross-device link"):
        if writer == "atomic_write":
            files.atomic_write(tmp_path / "out.bin", b"data")
        else:
            with files.atomic_open(tmp_path / "out.bin") as f:
                f.write(b"data")
    assert list(tmp_path.iterdir()) == []


def test_a_batch_into_its_input_folder_is_refused_before_anything_is_made(world, capsys):
    imgs = world / "inputs" / "imgs"
    before = snapshot(world)
    code = main(["batch", str(imgs), *flags(world), "--size", "70", *CANONICAL_RUN, "--out", str(imgs)])
    refused(code, [line for line in capsys.readouterr().err.splitlines() if line.strip()], "must be outside the input")
    assert snapshot(world) == before


def test_a_batch_input_named_like_the_batchs_own_files_fails_alone(world, capsys):
    imgs = world / "inputs" / "imgs"
    shutil.copytree(imgs, world / "inputs" / "batch.json")
    out = world / "bo"
    code = main(
        ["batch", str(imgs), str(world / "inputs" / "batch.json"), *flags(world), "--size", "70"]
        + [*CANONICAL_RUN, "--out", str(out)]
    )
    capsys.readouterr()
    assert code == 1
    summary = json.loads((out / "batch.json").read_text())
    assert (summary["done"], summary["failed"]) == (1, 1), summary
    failed = next(r for r in summary["inputs"] if r["status"] == "failed")
    assert failed["input"].endswith("batch.json") and "a name the batch writes" in failed["error"]
    assert (out / "imgs" / "run.json").is_file() and sorted(p.name for p in out.iterdir()) == [
        ".batch",
        "batch.json",
        "imgs",
    ]


def test_a_chunk_longer_than_the_image_list_is_cut_to_it(world, capsys, monkeypatch):
    """--chunk 100000 on 2 images pads no further than the power of two from the default
    chunk up that holds them (2 here, so the canonical program runs): before, all 100000
    steps ran (minutes for nothing)."""
    from rvggt_jax.app import memory_fit

    monkeypatch.setattr(memory_fit, "DEFAULT_CHUNK", 2)
    out = world / "out"
    code = main(
        ["reconstruct", str(world / "inputs" / "imgs"), *flags(world), "--size", "70", *CANONICAL_RUN]
        + ["--out", str(out), "--max-frames", "2", "--chunk", "100000"]
    )
    printed = capsys.readouterr()
    assert code == 0, printed.err
    assert "chunk: 2 frames (--chunk 100000 would pad the 2 frames" in printed.out
    record = json.loads((out / "run.json").read_text())
    assert record["stream"]["chunk"] == 2 and record["frames"] == 2


def test_a_chunk_whose_buffers_exceed_the_memory_is_refused_before_anything_is_made(world, capsys, monkeypatch):
    from rvggt_jax.app import resume

    monkeypatch.setattr(resume, "memory_limit_bytes", lambda: 2**20)  # 1 MiB: the 8 frames' buffers are 1.1
    before = snapshot(world)
    code, err = rvggt(world, capsys, "--out", str(world / "out"), "--chunk", "1000")
    refused(code, err, "a chunk of 8 frames (cut from --chunk 1000 to fit the input) needs", "use a smaller --chunk")
    assert snapshot(world) == before


def test_a_glob_that_would_read_the_runs_images_next_time_is_refused(world, capsys, monkeypatch):
    """'*/*.png' with --out frames_out would read frames_out/preview.png as a frame in its
    next run; --out . would read depth/*.png."""
    monkeypatch.chdir(world / "inputs")
    for out in ("frames_out", "."):
        before = snapshot(world)
        code = main(
            ["reconstruct", "*/*.png", *flags(world), "--size", "70", *CANONICAL_RUN, "--out", out, "--overwrite"]
        )
        err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
        refused(code, err, "as a frame next time")
        assert snapshot(world) == before


def test_a_refused_run_removes_every_folder_it_made(world, capsys):
    (world / "not-a-state.npz").write_bytes(b"PK\x03\x04 not a saved state")  # a zip's magic: read further
    code, err = rvggt(world, capsys, "--out", str(world / "n1" / "a" / "b"), "--resume", str(world / "not-a-state.npz"))
    refused(code, err)
    assert not (world / "n1").exists()


def test_a_batch_rerun_whose_glob_finds_its_own_out_resumes(world, capsys, monkeypatch):
    scenes = world / "scenes"
    shutil.copytree(world / "inputs" / "imgs", scenes / "A")
    monkeypatch.chdir(scenes)
    common = [*flags(world), "--size", "70", *CANONICAL_RUN, "--max-frames", "2", "--out", "results"]
    assert main(["batch", "A", *common]) == 0
    capsys.readouterr()
    assert main(["batch", "A", "results", *common]) == 0  # what `*/` gives the second time
    printed = capsys.readouterr()
    assert "results is this batch's --out" in printed.err
    summary = json.loads((scenes / "results" / "batch.json").read_text())
    assert [r["input"] for r in summary["inputs"]] == ["A"] and summary["skipped"] == 1


def test_one_batch_input_under_two_spellings_runs_once(world, capsys, monkeypatch):
    monkeypatch.chdir(world / "inputs")
    (world / "inputs" / "link").symlink_to(world / "inputs" / "imgs")
    common = [*flags(world), "--size", "70", *CANONICAL_RUN, "--max-frames", "2", "--out", str(world / "bo")]
    assert main(["batch", "imgs", "./imgs", "link", *common]) == 0
    capsys.readouterr()
    assert [r["input"] for r in json.loads((world / "bo" / "batch.json").read_text())["inputs"]] == ["./imgs"]


def test_out_holding_a_video_is_refused_in_words_that_say_so(world, capsys):
    import cv2
    import numpy as np

    video = world / "vids" / "clip.avi"
    video.parent.mkdir()
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (70, 56))
    for _ in range(3):
        writer.write(np.zeros((56, 70, 3), np.uint8))
    writer.release()
    before = snapshot(world)
    code = main(["reconstruct", str(video), *flags(world), "--size", "70", *CANONICAL_RUN, "--out", str(video.parent)])
    refused(
        code, [line for line in capsys.readouterr().err.splitlines() if line.strip()], "holds the input", "beside it"
    )
    assert snapshot(world) == before


def test_a_bind_mount_of_the_input_folder_is_that_folder(world, capsys):
    """Folders are compared by identity: a second mount of the input folder (Docker's
    `-v /data:/data -v /data/imgs:/in`) is refused as --out like the folder itself."""
    imgs, bound = world / "inputs" / "imgs", world / "bound"
    bound.mkdir()
    if subprocess.run(["mount", "--bind", str(imgs), str(bound)], capture_output=True).returncode != 0:
        pytest.skip("cannot bind-mount here (needs root and mount rights)")
    try:
        before = snapshot(imgs)
        code = main(["reconstruct", str(imgs), *flags(world), "--size", "70", *CANONICAL_RUN, "--out", str(bound)])
        refused(code, [line for line in capsys.readouterr().err.splitlines() if line.strip()], "outside the input")
        assert snapshot(imgs) == before
    finally:
        subprocess.run(["umount", str(bound)], check=True)
