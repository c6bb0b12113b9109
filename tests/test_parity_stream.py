"""Full-cache StreamVGGT parity with the official PyTorch outputs (fixtures README:
max |ours - ref| / max |ref| below 1e-4 for every output array, float32 on CPU)."""

import numpy as np
import pytest

import rvggt_jax
from rvggt_jax.parity import max_relative_error
from rvggt_jax.stream import PREDICTIONS
from weights_convert.convert import convert_file

TOL = 1e-4


def _check(params, cfg, ref_path):
    ref = np.load(ref_path)
    frames = ref["frames"].transpose(0, 2, 3, 1)
    _, out = rvggt_jax.stream(params, frames, cfg=cfg)
    for name in PREDICTIONS:
        err = max_relative_error(out[name], ref[name])
        assert err < TOL, f"{name}: max rel err {err:.3e}"


@pytest.mark.parametrize("fixture", ["tiny_stream_full.npz", "tiny_stream_full_392x518.npz"])
@pytest.mark.parametrize("ckpt", ["tiny_checkpoint.pth", "tiny_checkpoint.safetensors"])
def test_stream_full_matches_official(reference_dir, tiny_cfg, ckpt, fixture):
    cfg, params = rvggt_jax.load(reference_dir / ckpt, tiny_cfg)
    assert cfg == tiny_cfg
    _check(params, cfg, reference_dir / fixture)


def test_converted_file_round_trip(reference_dir, tiny_cfg, tmp_path):
    dst = tmp_path / "tiny.safetensors"
    convert_file(reference_dir / "tiny_checkpoint.pth", dst, tiny_cfg, show_progress=False)
    cfg, params = rvggt_jax.load(dst)  # config comes from the file's metadata
    assert cfg == tiny_cfg
    _check(params, cfg, reference_dir / "tiny_stream_full.npz")


def test_parity_command(reference_dir, tmp_path):
    from rvggt_jax.parity import main

    out = tmp_path / "out.npz"
    rc = main(
        [
            "stream",
            "--checkpoint",
            str(reference_dir / "tiny_checkpoint.pth"),
            "--config",
            str(reference_dir / "tiny_config.json"),
            "--frames",
            str(reference_dir / "tiny_stream_full.npz"),
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    got = np.load(out)
    assert set(got.files) == set(PREDICTIONS) | {"selected"}
    assert got["depth"].shape == (8, 56, 70, 1)


def test_parity_command_fails_on_mismatch(reference_dir, tmp_path):
    """The command must exit non-zero when the outputs do not match."""
    from rvggt_jax.parity import main

    ref = dict(np.load(reference_dir / "tiny_stream_full.npz"))
    ref["depth"] = ref["depth"] * 1.01
    bad = tmp_path / "bad.npz"
    np.savez(bad, **ref)
    rc = main(
        [
            "stream",
            "--checkpoint",
            str(reference_dir / "tiny_checkpoint.safetensors"),
            "--config",
            str(reference_dir / "tiny_config.json"),
            "--frames",
            str(bad),
            "--out",
            str(tmp_path / "o.npz"),
        ]
    )
    assert rc == 1
