"""The converter: full-size key manifest, strict two-sided checks, hostile pickles."""

import json
import pickle
import subprocess
import sys
import zipfile

import jax
import numpy as np
import pytest

from rvggt_jax.config import ModelConfig
from rvggt_jax.files import TEMPORARY_SUFFIX
from rvggt_jax.params import flatten, init_params
from rvggt_jax.porting.convert import ConversionError, infer_config, plan, read_checkpoint
from rvggt_jax.porting.mapping import skip_reason, target_of
from rvggt_jax.porting.torch_pickle import TorchCheckpoint, UnsafeCheckpointError


class _ShapeOnlySource:
    """A checkpoint described by its manifest: keys, shapes, dtypes, no data."""

    def __init__(self, manifest):
        self._m = manifest

    def keys(self):
        return list(self._m)

    def shape(self, k):
        return tuple(self._m[k]["shape"])

    def dtype_name(self, k):
        return {"float32": "F32"}.get(self._m[k]["dtype"], self._m[k]["dtype"])


def test_manifest_maps_onto_full_preset(reference_dir):
    manifest = json.loads((reference_dir / "streamvggt_state_dict_manifest.json").read_text())
    assert len(manifest) == 1797
    cfg = ModelConfig.streamvggt()
    abstract = flatten(jax.eval_shape(lambda k: init_params(cfg, k), jax.random.PRNGKey(0)))  # nothing allocated
    filled = {}
    skipped = 0
    for key, entry in manifest.items():
        t = target_of(key)
        if t is None:
            assert skip_reason(key), f"unmapped key {key}"
            skipped += 1
            continue
        want = abstract[t.name].shape if t.index is None else abstract[t.name].shape[1:]
        assert t.transform.shape(tuple(entry["shape"])) == want, key
        filled.setdefault(t.name, set()).add(t.index)
    assert skipped == 394 + 1  # the track head's tensors (no output of ours reads them) and the DINOv2 mask token
    for name, leaf in abstract.items():
        expect = (
            {None}
            if not any(
                name.startswith(p)
                for p in (
                    "aggregator/patch_embed/blocks/",
                    "aggregator/frame_blocks/",
                    "aggregator/global_blocks/",
                    "camera_head/trunk/",
                )
            )
            else set(range(leaf.shape[0]))
        )
        assert filled.get(name) == expect, name
    n_params = sum(int(np.prod(a.shape)) for a in abstract.values())
    assert n_params == 1_190_596_120 - 1024  # all but the track head and the mask token
    # The converter's own planner agrees, and infers the official architecture.
    source = _ShapeOnlySource(manifest)
    assert infer_config(source) == cfg
    plan(source, cfg)


def test_mismatch_lists_both_sides(reference_dir, tiny_cfg):
    src = read_checkpoint(reference_dir / "tiny_checkpoint.safetensors")
    manifest = {k: {"shape": list(src.shape(k)), "dtype": src.dtype_name(k)} for k in src.keys()}
    manifest.pop("camera_head.embed_pose.bias")
    manifest["aggregator.extra_thing.weight"] = {"shape": [3], "dtype": "F32"}
    manifest["depth_head.norm.weight"]["shape"] = [7]
    with pytest.raises(ConversionError) as e:
        plan(_ShapeOnlySource(manifest), tiny_cfg)
    msg = str(e.value)
    assert "- camera_head/embed_pose/bias" in msg
    assert "+ aggregator.extra_thing.weight" in msg
    assert "depth_head.norm.weight" in msg


def test_config_mismatch_is_reported(reference_dir):
    src = read_checkpoint(reference_dir / "tiny_checkpoint.pth")
    with pytest.raises(ConversionError, match="embed_dim"):
        infer_config(src, ModelConfig.streamvggt())
    with pytest.raises(ConversionError, match="pass a config"):
        infer_config(src)


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.marker}",))


def _torch_like_zip(path, payload):
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("archive/data.pkl", pickle.dumps(payload, protocol=2))
        z.writestr("archive/version", "3\n")


def test_hostile_pickle_is_refused_without_side_effect(tmp_path):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pth"
    _torch_like_zip(evil, {"aggregator.camera_token": _Evil(marker)})
    with pytest.raises(UnsafeCheckpointError, match="system"):
        TorchCheckpoint(evil)
    assert not marker.exists()
    # Through the real command: one clear line, exit code 2, nothing written.
    out = tmp_path / "out.safetensors"
    r = subprocess.run([sys.executable, "-m", "weights_convert", str(evil), str(out)], capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.startswith("error: refusing to load") and r.stderr.count("\n") == 1
    assert not marker.exists() and not out.exists()


def test_non_checkpoint_files_give_clear_errors(tmp_path):
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"hello world, not a checkpoint")
    r = subprocess.run(
        [sys.executable, "-m", "weights_convert", str(junk), str(tmp_path / "o.safetensors")],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and "neither a torch zip checkpoint nor a safetensors file" in r.stderr
    not_dict = tmp_path / "list.pth"
    _torch_like_zip(not_dict, [1, 2, 3])
    with pytest.raises(ValueError, match="not a flat state dict"):
        TorchCheckpoint(not_dict)


def test_pth_and_safetensors_hold_the_same_tensors(reference_dir):
    a = read_checkpoint(reference_dir / "tiny_checkpoint.pth")
    b = read_checkpoint(reference_dir / "tiny_checkpoint.safetensors")
    assert sorted(a.keys()) == sorted(b.keys())
    for k in list(a.keys())[:40]:
        np.testing.assert_array_equal(a.get(k), b.get(k))


def test_bfloat16_tensors_read_back_as_their_exact_float32_values(tmp_path):
    """A bfloat16 file (the writer rounds float32 to nearest even) reads back as float32
    equal to the bit patterns' top halves: checked against the raw bytes, bit by bit."""
    import ml_dtypes

    from rvggt_jax.safetensors_io import SafetensorsFile, write_streaming

    values = np.random.default_rng(0).standard_normal((33, 17)).astype(np.float32)
    values[0, :4] = [np.inf, -np.inf, 0.0, -0.0]
    path = tmp_path / "bf16.safetensors"
    write_streaming(path, [("w", values.shape, np.dtype(ml_dtypes.bfloat16), lambda: values)])
    source = SafetensorsFile(path)
    assert source.dtype_name("w") == "BF16"
    got = source.get("w")
    raw = np.frombuffer(path.read_bytes()[-values.size * 2 :], "<u2").reshape(values.shape)
    expected = (raw.astype(np.uint32) << 16).view(np.float32)
    assert got.dtype == np.float32 and np.array_equal(got.view(np.uint32), expected.view(np.uint32))
    finite = np.isfinite(values)
    assert np.all(np.abs(got[finite] - values[finite]) <= np.abs(values[finite]) * 2.0**-8)  # rounded to nearest
    assert np.array_equal(got[~finite], values[~finite])


def test_a_linear_layers_bfloat16_kernel_transposes_to_its_float32_bits():
    """The loader's transposed write of a bfloat16 [out, in] tensor into its float32
    [in, out] leaf equals numpy's cast of the transposed view, bit for bit, for all 65536
    bit patterns (NaNs, infinities and subnormals among them), at a width that is not a
    whole number of the write's column bands."""
    import ml_dtypes

    from rvggt_jax.porting.mapping import write_transposed

    patterns = np.random.default_rng(0).permutation(np.arange(2**16, dtype=np.uint32)).astype(np.uint16)
    a = patterns.reshape(512, 128).view(ml_dtypes.bfloat16)[:, :100]  # a strided view, as a .pth member's can be
    out = np.full((100, 512), np.nan, np.float32)
    write_transposed(a, out)
    assert np.array_equal(out.view(np.uint32), a.T.astype(np.float32).view(np.uint32))
    assert np.array_equal(out.view(np.uint32), (a.view(np.uint16).T.astype(np.uint32) << 16))


@pytest.mark.slow
def test_convert_cli_writes_atomically_and_refuses_overwrite(reference_dir, tmp_path):
    out = tmp_path / "tiny.safetensors"
    cmd = [
        sys.executable,
        "-m",
        "weights_convert",
        str(reference_dir / "tiny_checkpoint.pth"),
        str(out),
        "--config",
        str(reference_dir / "tiny_config.json"),
        "--quiet",
    ]
    assert subprocess.run(cmd, capture_output=True).returncode == 0
    assert out.is_file() and not [p for p in tmp_path.iterdir() if p.name.endswith(TEMPORARY_SUFFIX)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 2 and "--overwrite" in r.stderr
