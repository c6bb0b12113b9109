"""Shape-typed fields at the seams (jaxtyping), and strict dtypes, checked where the tests ask.

The stream's pytrees (`StreamState`, `SpatialMemory`, `History`, `FrameOutputs`) annotate
every array field with its dtype kind and named dimensions, e.g. `Int[Array, "slots"]`.
`check(...)` verifies them with one set of dimension names, so "slots" in one field is
"slots" in every other. It runs only when `RVGGT_CHECK_SHAPES=1` (tests/conftest.py sets
it for the test session) and at trace time inside jit, so a user's run pays nothing.

`strict_dtypes()` traces the stream's step and the training loss under JAX's strict dtype
promotion in the same session (an int32 meeting a float, a float32 meeting a bfloat16, is
then an error, not a silent widening); optax's own updates stay outside it.
"""

import contextlib
import dataclasses
import functools
import os
import typing

import jax
from jaxtyping import Array, Bool, Float, Int, Shaped, jaxtyped

__all__ = ["Array", "Bool", "Float", "Int", "Shaped", "check", "enabled", "strict_dtypes"]


def enabled() -> bool:
    return os.environ.get("RVGGT_CHECK_SHAPES") == "1"


@functools.cache
def _hints(cls: type) -> dict:
    return typing.get_type_hints(cls)


def _pairs(name: str, value) -> list[tuple[str, object, object]]:
    """(path, value, hint) of every annotated array field of a dataclass `value`, nested
    dataclasses included."""
    pairs = []
    for field in dataclasses.fields(value):
        item, hint = getattr(value, field.name), _hints(type(value)).get(field.name)
        path = f"{name}.{field.name}"
        if dataclasses.is_dataclass(item):
            pairs += _pairs(path, item)
        elif getattr(hint, "__module__", "").startswith("jaxtyping") or "jaxtyping" in repr(hint):
            pairs.append((path, item, hint))
    return pairs


@jaxtyped(typechecker=None)
def _check_all(pairs: list[tuple[str, object, object]]) -> None:
    for path, value, hint in pairs:
        if not isinstance(value, hint):
            got = f"{getattr(value, 'dtype', type(value).__name__)}{list(getattr(value, 'shape', ()))}"
            raise TypeError(f"{path} is {got}, not {hint} (dimensions as the other fields name them)")


def check(**named) -> None:
    """Checks each named dataclass (its annotated fields) or (array, hint) pair against
    one set of dimension names; a no-op unless shape checks are enabled."""
    if not enabled():
        return
    pairs = []
    for name, value in named.items():
        if isinstance(value, tuple) and len(value) == 2 and not dataclasses.is_dataclass(value):
            pairs.append((name, *value))
        else:
            pairs += _pairs(name, value)
    _check_all(pairs)


def strict_dtypes():
    """A context: JAX's strict dtype promotion while checks are enabled, else nothing."""
    return jax.numpy_dtype_promotion("strict") if enabled() else contextlib.nullcontext()
