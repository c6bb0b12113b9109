"""The stream's pytrees carry shape-typed fields (`rvggt_jax.shapes`, jaxtyping), and the
test session checks them at every traced step (conftest sets RVGGT_CHECK_SHAPES=1)."""

import jax.numpy as jnp
import pytest

from rvggt_jax import shapes
from rvggt_jax.presets import PRESETS
from rvggt_jax.shapes import Array, Float
from rvggt_jax.state import init_state

CFG = PRESETS["small"][0]


def test_the_session_checks_shapes():
    assert shapes.enabled()


@pytest.mark.parametrize("cache_dtype", ["float32", "int8"])
def test_a_new_state_passes_and_a_field_of_another_size_is_named(cache_dtype):
    state = init_state(CFG, (28, 28), 5, jnp.dtype(cache_dtype))
    shapes.check(state=state, image=(jnp.zeros((28, 28, 3)), Float[Array, "height width 3"]))
    with pytest.raises(TypeError, match=r"state\.tombstoned is bool\[4\]"):  # 4 slots where the rest say 5
        shapes.check(state=state.replace(tombstoned=state.tombstoned[:4]))
    with pytest.raises(TypeError, match=r"state\.memory\.cell"):  # nested dataclasses are checked too
        shapes.check(state=state.replace(memory=state.memory.replace(cell=state.memory.cell[:, :3])))
    with pytest.raises(TypeError, match=r"state\.frame_ids is float32"):  # the dtype kind too
        shapes.check(state=state.replace(frame_ids=state.frame_ids.astype(jnp.float32)))


def test_the_check_is_off_outside_the_tests(monkeypatch):
    monkeypatch.setenv("RVGGT_CHECK_SHAPES", "0")
    state = init_state(CFG, (28, 28), 5)
    shapes.check(state=state.replace(tombstoned=state.tombstoned[:4]))  # not checked: no error
