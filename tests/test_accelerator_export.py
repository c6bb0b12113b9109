"""The accelerator programs, lowered for their chips on this CPU-only machine with
`jax.export`: one step and one chunk (the scan) of the tiny config in bfloat16 for CUDA
("xla", "pallas") and TPU ("xla", "splash"). Each module must hold its kernel's call
(Triton for "pallas", Mosaic for "splash", none for "xla"), no host callback, and no
float32 copy of the bfloat16 K/V cache. "cudnn" needs cuDNN to be detectable, so it
lowers only on a machine with the device."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import export

import rvggt_jax
from rvggt_jax.params import init_params
from rvggt_jax.presets import PRESETS
from rvggt_jax.retrieval import RetrievalConfig
from rvggt_jax.state import init_state
from rvggt_jax.stream import _scan_frames

TRITON = "__gpu$xla.gpu.triton"
HW = (56, 70)
CASES = [("cuda", "xla", None), ("cuda", "pallas", TRITON), ("tpu", "xla", None), ("tpu", "splash", "tpu_custom_call")]


@pytest.fixture(scope="module")
def shapes():
    cfg = PRESETS["tiny"][0]
    params = jax.eval_shape(lambda k: init_params(cfg, k), jax.random.PRNGKey(0))
    state = jax.eval_shape(lambda: init_state(cfg, HW, 6, jnp.bfloat16))
    return cfg, params, state


def exported_text(fn, platform: str, *args) -> str:
    # Pallas-on-Triton's custom call is not on export's list of stable calls yet.
    checks = [export.DisabledSafetyCheck.custom_call(TRITON)] if platform == "cuda" else []
    return export.export(jax.jit(fn), platforms=[platform], disabled_checks=checks)(*args).mlir_module()


def custom_calls(text: str) -> set[str]:
    return set(re.findall(r"custom_call @([\w$.]+)", text))


def float32_sizes(text: str) -> set[int]:
    """Element counts of every float32 tensor type in the module."""
    return {int(np.prod([int(d) for d in dims.split("x")])) for dims in re.findall(r"tensor<([\dx]+)xf32>", text)}


@pytest.mark.parametrize("platform, backend, kernel", CASES)
@pytest.mark.parametrize("program", ["step", "chunk"])
def test_accelerator_program_lowers_for_its_chip(platform, backend, kernel, program, shapes):
    cfg, params, state = shapes
    options = rvggt_jax.StreamOptions(dtype="bfloat16", retrieval=RetrievalConfig(top_k=3, anchor=1), attention=backend)
    if program == "step":
        fn = lambda p, s, x: rvggt_jax.step(p, s, x, cfg=cfg, options=options)  # noqa: E731
        inputs = jax.ShapeDtypeStruct(HW + (3,), jnp.float32)
    else:
        fn = lambda p, s, x: _scan_frames(p, s, x, cfg, options)  # noqa: E731
        inputs = jax.ShapeDtypeStruct((4, *HW, 3), jnp.float32)
    text = exported_text(fn, platform, params, state, inputs)
    calls = custom_calls(text)
    assert (kernel in calls) if kernel else not calls, calls
    assert not [c for c in calls if "callback" in c.lower()] and "host_callback" not in text
    sizes = float32_sizes(text)
    assert state.k.size not in sizes and state.v.size not in sizes


@pytest.mark.parametrize("platform, backend, kernel", [c for c in CASES if c[2]])
def test_an_int8_cache_lowers_for_its_chip_without_a_float32_copy(platform, backend, kernel, shapes):
    """bfloat16 compute over an int8 cache (codes and scales) on the chips' kernels: only the
    selected frames are dequantised, so no float32 array of the cache's size is in the module."""
    cfg, params, _ = shapes
    state = jax.eval_shape(lambda: init_state(cfg, HW, 6, "int8"))
    retrieval = RetrievalConfig(top_k=3, anchor=1)
    options = rvggt_jax.StreamOptions(dtype="bfloat16", retrieval=retrieval, attention=backend, cache_dtype="int8")
    fn = lambda p, s, x: rvggt_jax.step(p, s, x, cfg=cfg, options=options)  # noqa: E731
    text = exported_text(fn, platform, params, state, jax.ShapeDtypeStruct(HW + (3,), jnp.float32))
    assert kernel in custom_calls(text) and state.k.dtype == jnp.int8
    sizes = float32_sizes(text)
    assert state.k.size not in sizes and state.v.size not in sizes


def test_the_float32_copy_check_can_fail(shapes):
    """The detector above finds a float32 copy of the cache where there is one."""
    _, _, state = shapes
    text = exported_text(lambda s: s.k.astype(jnp.float32).sum(), "cuda", state)
    assert state.k.size in float32_sizes(text)


def test_cudnn_lowers_only_where_cudnn_is_detectable(shapes):
    cfg, params, state = shapes
    options = rvggt_jax.StreamOptions(dtype="bfloat16", retrieval=RetrievalConfig(top_k=3, anchor=1), attention="cudnn")
    fn = lambda p, s, x: rvggt_jax.step(p, s, x, cfg=cfg, options=options)  # noqa: E731
    image = jax.ShapeDtypeStruct(HW + (3,), jnp.float32)
    try:
        text = exported_text(fn, "cuda", params, state, image)
    except RuntimeError as error:
        if "cuDNN is not detected" not in str(error):
            raise
        pytest.skip("needs the device: cuDNN is not detectable here (experiments/gpu_checks.py runs it on a GPU)")
    assert any("cudnn" in c for c in custom_calls(text))
