"""The memory rules of a run (`app.memory_fit`), as pure functions of shapes and a limit:
no run, no CLI. The CLI's own messages are tested in test_cli and test_output_contract."""

import jax.numpy as jnp
import pytest

from rvggt_jax.app import UserError
from rvggt_jax.app.memory_fit import CHUNK_FLOATS_PER_PIXEL, check_chunk, fit_capacity, fit_chunk, state_bytes
from rvggt_jax.config import DEFAULT_CAPACITY, DEFAULT_CHUNK
from rvggt_jax.presets import PRESETS
from rvggt_jax.state import init_state

CFG = PRESETS["small"][0]
HW = (28, 28)


def test_state_bytes_are_the_states_own_and_affine_in_its_slots():
    made = init_state(CFG, HW, 3, jnp.float32)
    assert state_bytes(CFG, HW, 3, jnp.float32) == made.nbytes
    one, two, five = (state_bytes(CFG, HW, c, jnp.float32) for c in (1, 2, 5))
    assert five - one == 4 * (two - one) > 0
    assert state_bytes(CFG, HW, 5, jnp.int8) < five  # an int8 cache is smaller


def test_a_chunk_is_cut_to_the_power_of_two_that_holds_an_exact_input():
    assert fit_chunk(100, None) == (100, "")  # a video or a live source: as asked
    chunk, note = fit_chunk(100, 3)
    assert chunk == DEFAULT_CHUNK and "would pad the 3 frames" in note  # never below the default chunk
    assert fit_chunk(100, 2 * DEFAULT_CHUNK + 1)[0] == 4 * DEFAULT_CHUNK
    assert fit_chunk(2, 50) == (2, "")  # already shorter: kept, no note


def test_a_chunk_whose_buffers_exceed_the_limit_is_refused():
    needed = 16 * HW[0] * HW[1] * CHUNK_FLOATS_PER_PIXEL * 4
    check_chunk(16, 16, HW, needed)  # exactly the limit fits
    check_chunk(16, 16, HW, None)  # the machine's memory unknown: nothing to check
    with pytest.raises(UserError, match="a chunk of 16 frames needs .* use a smaller --chunk"):
        check_chunk(16, 16, HW, needed - 1)
    with pytest.raises(UserError, match=r"cut from --chunk 1000 to fit the input"):
        check_chunk(32, 1000, (2000, 2000), 2**20)


def _bytes(fixed: int, per_slot: int):
    return lambda slots: fixed + slots * per_slot


def test_a_fitted_capacity_is_the_most_slots_in_half_the_limit():
    bytes_of = _bytes(1000, 100)
    capacity, how = fit_capacity(None, 4, bytes_of, 2 * (1000 + 7 * 100) + 99, "28x28")
    assert capacity == 7 and how.startswith("fitted to half of the")
    assert fit_capacity(None, 4, bytes_of, 2**40, "28x28")[0] == DEFAULT_CAPACITY  # capped
    assert fit_capacity(None, 4, bytes_of, None, "28x28") == (
        DEFAULT_CAPACITY,
        "default (the machine's memory is unknown)",
    )
    assert fit_capacity(None, 4, bytes_of, 2 * (1000 + 5 * 100), "28x28")[0] == 5  # budget + 1: the smallest


def test_a_capacity_below_the_budget_plus_one_or_over_the_limit_is_refused():
    bytes_of = _bytes(1000, 100)
    with pytest.raises(UserError, match=r"the smallest stream \(5 slots.*--cache-dtype int8"):
        fit_capacity(None, 4, bytes_of, 2 * (1000 + 5 * 100) - 1, "28x28")
    assert fit_capacity(9, 4, bytes_of, 1900, "28x28") == (9, "given")  # the state once, not twice
    with pytest.raises(UserError, match="--capacity 9 needs .* at 28x28"):
        fit_capacity(9, 4, bytes_of, 1899, "28x28")
