"""The full 1.2B architecture (24 layers of 1024 channels, 16 heads of 64) through the real
`rvggt reconstruct` process: a randomly initialised checkpoint in the official key layout
(every key and shape of the official state dict, from the fixtures' manifest), at a small
frame size so that CI runs it every time. The network's numbers are checked against the
official code elsewhere (tests/test_parity_*.py); this checks that the full-size paths load,
stream and export under the tool."""

import json
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from rvggt_jax.config import ModelConfig
from rvggt_jax.testing import write_images, write_official_checkpoint


@pytest.mark.slow
def test_the_full_architecture_runs_end_to_end_in_the_cli(reference_dir, tmp_path):
    manifest = json.loads((reference_dir / "streamvggt_state_dict_manifest.json").read_text())
    checkpoint = write_official_checkpoint(tmp_path / "streamvggt_random.safetensors", manifest_shapes(manifest))
    frames = write_images(tmp_path / "frames", 3, size=(56, 42))
    out = tmp_path / "out"
    command = [sys.executable, "-m", "rvggt_jax.cli", "reconstruct", frames, "--weights", checkpoint]
    # One chunk of the 3 frames (the default 8 would pad them to 8 full-model steps).
    command += ["--size", "28", "--chunk", "3", "--out", out]
    done = subprocess.run([*map(str, command)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "Traceback" not in done.stderr

    record = json.loads((out / "run.json").read_text())
    full = ModelConfig.streamvggt().to_dict()
    assert {k: record["model"][k] for k in full} == full  # the official model's config, read from the file
    assert record["model"]["parameters"] > 1.1e9
    assert record["status"] == "done" and record["frames"] == 3 and record["image_size_hw"] == [28, 28]
    # default options: the capacity fitted to this machine, the state it reports is that capacity's
    assert record["stream"]["capacity_from"].startswith("fitted") and record["stream"]["state_bytes"] > 0
    depth = [np.asarray(Image.open(out / "depth" / f"{i:06d}.png")) for i in range(3)]
    assert all(d.shape == (28, 28) for d in depth)
    assert all(np.isfinite(np.load(out / "depth" / f"{i:06d}_conf.npy")).all() for i in range(3))
    assert len(json.loads((out / "cameras.json").read_text())["frames"]) == 3


def manifest_shapes(manifest: dict) -> dict[str, tuple[int, ...]]:
    return {key: tuple(entry["shape"]) for key, entry in manifest.items()}
