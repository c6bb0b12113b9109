"""How much a run may hold: pure functions of shapes and a memory limit.

Nothing here reads the machine: the caller passes `limit` (bytes this process may use,
None where unknown: `resources.memory_limit_bytes`) and the state's bytes as a function
of its slots, so every rule is tested without a run or the CLI.
"""

from collections.abc import Callable

import jax

from rvggt_jax.app import UserError
from rvggt_jax.config import DEFAULT_CAPACITY, DEFAULT_CHUNK, ModelConfig
from rvggt_jax.state import init_state

# Floats a frame holds in a chunk's buffers: its image (3) and its outputs (depth, its
# confidence, the world points (3), theirs).
CHUNK_FLOATS_PER_PIXEL = 3 + 6


def size_text(nbytes: float) -> str:
    if nbytes >= 2**30:
        return f"{nbytes / 2**30:.2f} GiB"
    return f"{nbytes / 2**20:.1f} MiB" if nbytes >= 2**20 else f"{nbytes / 2**10:.1f} KiB"


def state_bytes(cfg: ModelConfig, image_hw: tuple[int, int], capacity: int, kv_dtype) -> int:
    """Bytes of a new state of `capacity` slots at `image_hw` (H, W): shapes only, from
    `jax.eval_shape` of `init_state`, so this is the state's own layout, never a formula."""
    return jax.eval_shape(lambda: init_state(cfg, image_hw, capacity, kv_dtype)).nbytes


def slot_and_fixed(bytes_of: Callable[[int], int]) -> tuple[int, int]:
    """(bytes a slot, bytes of everything else) of a state whose bytes are `bytes_of(slots)`."""
    one, two = bytes_of(1), bytes_of(2)
    return two - one, 2 * one - two


def fit_chunk(asked: int, exact_frames: int | None) -> tuple[int, str]:
    """Frames per scan call and a note for the log ("" when none).

    `asked` (--chunk), but for an input whose count is exact (`exact_frames`, an image
    list's frames still to stream) at most the power of two from DEFAULT_CHUNK up that
    holds them: a longer chunk pads the list with compute for nothing, and inputs of
    similar lengths share a program."""
    if exact_frames is None:
        return asked, ""
    chunk = min(asked, max(DEFAULT_CHUNK, 1 << max(exact_frames - 1, 0).bit_length()))
    if chunk == asked:
        return chunk, ""
    return chunk, f"chunk: {chunk} frames (--chunk {asked} would pad the {exact_frames} frames with steps for nothing)"


def check_chunk(chunk: int, asked: int, image_hw: tuple[int, int], limit: int | None) -> None:
    """Refuses a chunk whose frame buffers alone (the images and their outputs, float32)
    exceed `limit`; `asked`: the --chunk it was cut from."""
    h, w = image_hw
    nbytes = chunk * h * w * CHUNK_FLOATS_PER_PIXEL * 4
    if limit is not None and nbytes > limit:
        cut = f" (cut from --chunk {asked} to fit the input)" if chunk < asked else ""
        raise UserError(
            f"a chunk of {chunk} frames{cut} needs {size_text(nbytes)} of frame buffers at {w}x{h}, more than the "
            f"{size_text(limit)} here; use a smaller --chunk"
        )


def fit_capacity(
    asked: int | None, budget: int, bytes_of: Callable[[int], int], limit: int | None, hw: str
) -> tuple[int, str]:
    """A new state's slots and how they were chosen.

    asked: --capacity (None: fitted); budget: the retrieval budget (history frames a
    step attends); bytes_of(slots): the state's bytes (`state_bytes`); hw: "WxH" for the
    messages. Given: refused if the state alone exceeds `limit` (it lives once: the
    chunk driver donates each state to the next call). Not given: the most slots, at
    most DEFAULT_CAPACITY, whose state fits half of `limit` (the other half is the
    network, its activations and the host's buffers), and at least the budget plus one
    (the anchor and the retrieved frames, and the frame being written); refused if even
    that does not fit."""
    if asked is not None:
        nbytes = bytes_of(asked)
        if limit is not None and nbytes > limit:
            raise UserError(
                f"--capacity {asked} needs {size_text(nbytes)} of stream memory at {hw}, more than the "
                f"{size_text(limit)} here; use a smaller --capacity or --size, or --cache-dtype int8"
            )
        return asked, "given"
    smallest = budget + 1
    if limit is None:
        return DEFAULT_CAPACITY, "default (the machine's memory is unknown)"
    per_slot, fixed = slot_and_fixed(bytes_of)
    fits = int((limit / 2 - fixed) // per_slot)
    if fits < smallest:
        raise UserError(
            f"the smallest stream ({smallest} slots: the budget of {smallest - 1} frames and the one being written) "
            f"needs {size_text(fixed + smallest * per_slot)} at {hw}, more than half of the {size_text(limit)} here; "
            "use a smaller --size or --top-k, or --cache-dtype int8"
        )
    return min(DEFAULT_CAPACITY, fits), f"fitted to half of the {size_text(limit)} here (at most {DEFAULT_CAPACITY})"
