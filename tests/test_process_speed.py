"""The whole-process benchmark's arithmetic and command lines, without running a model:
a frame costs the difference of the walls over the difference of the lengths, every
program is warmed up at both lengths before it is timed, and the tool's command line is one
`rvggt reconstruct` accepts."""

import argparse

import numpy as np

from experiments import process_speed
from rvggt_jax.cli import build_parser


def _args(**changes):
    args = dict(
        lengths=[50, 90],
        repeats=2,
        policies=["segment"],
        top_k=47,
        anchor=1,
        attention="auto",
        dtype="float32",
        official="/checkout",
        official_python="/torch/python",
    )
    return argparse.Namespace(**{**args, **changes})


def test_a_frame_costs_the_walls_difference_over_the_lengths(tmp_path, monkeypatch):
    frames = np.zeros((90, 28, 42, 3), np.float32)
    process_speed.write_inputs(frames, [50, 90], tmp_path)
    walls = {  # (program, T): seconds of each call, in order
        ("official", 50): [1.0, 10.0, 12.0],
        ("official", 90): [1.0, 50.0, 48.0],
        ("parity", 50): [9.0, 20.0, 21.0],
        ("parity", 90): [9.0, 36.0, 37.0],
    }
    calls = []

    def fake_run(cmd):
        program = "official" if cmd[0] == "/torch/python" else "parity"
        t = 90 if any("_90" in part for part in cmd) else 50
        calls.append((program, t))
        return walls[(program, t)].pop(0), 100.0 * t

    monkeypatch.setattr(process_speed, "run_process", fake_run)
    result = process_speed.measure(_args(), tmp_path, ["official", "parity"])
    # Warm-up: every program at both lengths before any timed run.
    assert calls[:4] == [("official", 50), ("official", 90), ("parity", 50), ("parity", 90)]
    assert result["official"]["ms_per_frame_each_repeat"] == [1000.0, 900.0]  # (50-10)/40 s, (48-12)/40 s
    assert result["official"]["ms_per_frame"] == 950.0
    assert result["parity"]["ms_per_frame_each_repeat"] == [400.0, 400.0]
    assert result["parity"]["peak_rss_mib"] == {"50": 5000.0, "90": 9000.0}


def test_the_tools_command_is_one_rvggt_reconstruct_accepts(tmp_path):
    frames = np.random.default_rng(0).uniform(0, 1, (3, 28, 42, 3)).astype(np.float32)
    process_speed.write_inputs(frames, [2, 3], tmp_path)
    cmd = process_speed.command("reconstruct", 3, tmp_path, _args(lengths=[2, 3]))
    parsed = build_parser().parse_args(cmd[cmd.index("reconstruct") :])
    assert (parsed.policy, parsed.top_k, int(parsed.size)) == ("segment", 47, 42)
    assert sorted(p.name for p in (tmp_path / "images_3").iterdir()) == ["00000.png", "00001.png", "00002.png"]
    assert np.load(tmp_path / "frames_3.npz")["frames"].shape == (3, 3, 28, 42)
