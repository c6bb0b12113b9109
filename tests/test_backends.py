"""The attention backends are one table (`attention_backends.BACKEND_TABLE`): the config's
names, the refusals, the gradient routing and the CLI's help all come from it."""

import pytest

from rvggt_jax import attention_backends
from rvggt_jax.config import BACKENDS
from rvggt_jax.nn import history_attention
from rvggt_jax.nn.history_attention import resolve_backend


def test_the_table_names_every_backend_once_and_routes_their_gradients():
    names = [b.name for b in attention_backends.BACKEND_TABLE]
    assert tuple(names) == BACKENDS and len(set(names)) == len(names)
    assert "xla" in history_attention.NATIVE_GRADIENT  # the reference every other backend's VJP comes from
    assert {b.gradient for b in attention_backends.BACKEND_TABLE} <= {"native", "reference"}
    assert all(b.refusal for b in attention_backends.BACKEND_TABLE if b.platforms is not None)


@pytest.mark.parametrize("info", [b for b in attention_backends.BACKEND_TABLE if b.platforms is not None])
def test_a_backend_elsewhere_than_its_platforms_is_refused_in_its_own_line(info):
    elsewhere = next(p for p in ("cpu", "gpu", "tpu") if p not in info.platforms)
    with pytest.raises(ValueError) as refused:
        resolve_backend(info.name, elsewhere, (info.dtypes or ("float32",))[0])
    assert str(refused.value) == info.refusal.format(platform=elsewhere) and "\n" not in str(refused.value)


def test_a_dtype_the_backend_lacks_is_refused():
    with pytest.raises(ValueError, match="attention 'cudnn' runs in bfloat16 only"):
        resolve_backend("cudnn", "gpu", "float32")
    assert resolve_backend("xla", "cpu", "bfloat16") == "xla"
    assert resolve_backend("blocked", "metal", "float32") == "blocked"  # no platform named: wherever JAX runs


def test_the_cli_help_describes_every_backend():
    from rvggt_jax.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    help_text = next(a.help for a in sub.choices["reconstruct"]._actions if a.dest == "attention")
    for info in attention_backends.BACKEND_TABLE:
        assert f"{info.name} ({info.description})" in help_text
