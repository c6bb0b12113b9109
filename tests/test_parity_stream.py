"""Full-cache StreamVGGT parity with the official PyTorch outputs: the fixtures README's
global check (max |ours - ref| / max |ref| below 1e-4 for every output array) and,
beside it, an elementwise one (`rvggt_jax.parity.ELEMENTWISE`: rtol and atol per output,
tighter on the small values the global check cannot see), float32 on CPU.

The two checkpoint formats hold the same tensors (tests/test_converter.py) and load to
the same bits (here), so each frame size is streamed once, from one of them. When a
check fails, `python -m rvggt_jax.parity layers` says which layer departs first."""

import jax
import numpy as np
import pytest

import rvggt_jax
from rvggt_jax.parity import compare_outputs
from rvggt_jax.porting.convert import convert_file
from rvggt_jax.retrieval import RetrievalConfig
from rvggt_jax.stream import PREDICTIONS

# Policy "full" with a budget of 3 (anchor 1 + top_k 2): past frame 3 every frame attends
# to more frames than the budget, so this passes only if "full" really ignores it.
FULL_PAST_THE_BUDGET = rvggt_jax.StreamOptions(retrieval=RetrievalConfig(policy="full", top_k=2, anchor=1))


def _assert_bitwise_equal(a, b):
    for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=jax.tree_util.keystr(path))
    assert jax.tree.structure(a) == jax.tree.structure(b)


@pytest.mark.parametrize(
    "fixture, ckpt",
    [("tiny_stream_full.npz", "tiny_checkpoint.pth"), ("tiny_stream_full_392x518.npz", "tiny_checkpoint.safetensors")],
)
def test_stream_full_matches_official(reference_dir, tiny_cfg, fixture, ckpt):
    cfg, params = rvggt_jax.load(reference_dir / ckpt, tiny_cfg)
    assert cfg == tiny_cfg
    ref = np.load(reference_dir / fixture)
    _, out = rvggt_jax.stream(params, ref["frames"].transpose(0, 2, 3, 1), cfg=cfg, options=FULL_PAST_THE_BUDGET)
    failures = compare_outputs(out, ref, PREDICTIONS)
    assert not failures, "\n".join(failures)
    t = ref["frames"].shape[0]
    selected = np.asarray(out["selected"])
    for i in range(t):  # every earlier frame, whatever the budget
        assert sorted(selected[i][selected[i] >= 0].tolist()) == list(range(i))


def test_both_checkpoint_formats_and_a_converted_file_load_the_same_bits(reference_dir, tiny_cfg, tmp_path):
    _, from_pth = rvggt_jax.load(reference_dir / "tiny_checkpoint.pth", tiny_cfg)
    _, from_safetensors = rvggt_jax.load(reference_dir / "tiny_checkpoint.safetensors", tiny_cfg)
    _assert_bitwise_equal(from_pth, from_safetensors)
    dst = tmp_path / "tiny.safetensors"
    convert_file(reference_dir / "tiny_checkpoint.pth", dst, tiny_cfg, show_progress=False)
    cfg, converted = rvggt_jax.load(dst)  # the config comes from the file's metadata
    assert cfg == tiny_cfg
    _assert_bitwise_equal(converted, from_pth)


def test_parity_command_writes_the_outputs_and_fails_on_a_mismatch(reference_dir, tmp_path, capsys):
    """The command streams, writes every output and exits 1 when one does not match
    (depth moved by 1 %: every other output still passes)."""
    from rvggt_jax.parity import main

    ref = dict(np.load(reference_dir / "tiny_stream_full.npz"))
    ref["depth"] = ref["depth"] * 1.01
    bad = tmp_path / "bad.npz"
    np.savez(bad, **ref)
    out = tmp_path / "o.npz"
    config = ["--config", str(reference_dir / "tiny_config.json"), "--frames", str(bad), "--out", str(out)]
    config += ["--top-k", "2"]  # FULL_PAST_THE_BUDGET: the program of the parity test above
    rc = main(["stream", "--checkpoint", str(reference_dir / "tiny_checkpoint.safetensors"), *config])
    assert rc == 1
    got = np.load(out)
    assert set(got.files) == set(PREDICTIONS) | {"selected"}
    assert got["depth"].shape == (8, 56, 70, 1)
    verdicts = {line.split()[0]: line.split()[-1] for line in capsys.readouterr().out.splitlines()[1:]}
    assert verdicts == {name: "FAIL" if name == "depth" else "ok" for name in PREDICTIONS}


@pytest.mark.slow
def test_layer_diagnostic_names_the_first_departing_layer_and_frame(reference_dir, tiny_cfg, tmp_path, capsys):
    """`parity layers` against a dump in the official runner's format: our own layers
    with layer 2 moved from frame 3 on, then the layers intact and the depth moved."""
    from rvggt_jax.parity import layer_tokens, main

    cfg, params = rvggt_jax.load(reference_dir / "tiny_checkpoint.safetensors", tiny_cfg)
    frames = np.load(reference_dir / "tiny_stream_full.npz")["frames"]
    np.savez(tmp_path / "frames.npz", frames=frames)
    # The command given --top-k 2 streams as the parity test above: its program, and the
    # layer program this test compiles is the command's too.
    layers, outputs = layer_tokens(params, frames.transpose(0, 2, 3, 1), cfg=cfg, options=FULL_PAST_THE_BUDGET)
    assert layers.shape == (8, cfg.depth, cfg.tokens_per_frame(56, 70), 2 * cfg.embed_dim)
    # Keeping every layer changes nothing the step computes: its outputs bit for bit.
    _, streamed = rvggt_jax.stream(params, frames.transpose(0, 2, 3, 1), cfg=cfg, options=FULL_PAST_THE_BUDGET)
    np.testing.assert_array_equal(outputs["pose_enc"], np.asarray(streamed["pose_enc"]))
    moved = layers.copy()
    moved[3:, 2] *= 1.001
    np.savez(tmp_path / "official.npz", layer_tokens=moved, **outputs)
    args = ["layers", "--checkpoint", str(reference_dir / "tiny_checkpoint.safetensors"), "--top-k", "2"]
    args += ["--config", str(reference_dir / "tiny_config.json"), "--frames"]
    args += [str(tmp_path / "frames.npz"), "--official", str(tmp_path / "official.npz")]
    assert main(args) == 1
    printed = capsys.readouterr().out
    assert "first departs at layer 2 (frame 3)" in printed and "layer   1  max rel err 0.000e+00  ok" in printed
    np.savez(tmp_path / "official.npz", layer_tokens=layers, **{**outputs, "depth": outputs["depth"] * 1.01})
    assert main(args) == 1
    assert "every layer matches; the heads depart: depth" in capsys.readouterr().out
