"""The output options are one table (`app.output_options.OPTIONS`): the parser's flags,
the demo's defaults and `OutputSettings` are made from it, so none can drift."""

import argparse
import dataclasses

from rvggt_jax.app.output_options import OPTIONS, add_output_options, settings_from
from rvggt_jax.app.run_spec import OutputSettings
from rvggt_jax.cli import build_parser


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    add_output_options(p)
    return p


def test_every_setting_but_the_known_intrinsics_has_one_flag():
    fields = [f.name for f in dataclasses.fields(OutputSettings)]
    assert sorted(o.field for o in OPTIONS) == sorted(set(fields) - {"intrinsics"})
    assert len({o.flag for o in OPTIONS}) == len(OPTIONS)


def test_no_flags_give_the_settings_defaults_and_each_flag_its_field():
    args = _parser().parse_args([])
    args.chunk = OutputSettings().chunk  # decided by the input's kind (commands), not the parser
    assert settings_from(args) == OutputSettings()
    given = _parser().parse_args(
        ["--chunk", "3", "--conf", "10", "--voxel", "0.5", "--max-points", "7", "--no-depth", "--points", "depth"]
        + ["--no-colmap-images", "--colmap-text", "--loop-gap", "4", "--loop-z", "1.5"]
    )
    expected = OutputSettings(3, 10.0, 0.5, False, 7, False, "depth", None, True, 4, 1.5)
    assert settings_from(given) == expected


def test_the_demo_and_reconstruct_share_the_defaults():
    ap = build_parser()
    demo = ap.parse_args(["demo"])
    reconstruct = ap.parse_args(["reconstruct", "x", "--weights", "w", "--out", "o"])
    reconstruct.chunk = demo.chunk  # the demo's own chunk (4); reconstruct's is the input's kind's
    assert settings_from(demo) == settings_from(reconstruct)
    assert demo.chunk == 4 and settings_from(demo) == dataclasses.replace(OutputSettings(), chunk=4)
