"""Command-line options shared by every entry point: the stream options, `--size HxW`,
and the model (`--config`, `--weights`), built and read in one place.

Each script picks its own defaults (`add_stream_arguments(parser, capacity=None, ...)`)
but spells every option the same way and turns it into a `StreamOptions` with the same
checks (`stream_options`).
"""

import argparse
import sys
from collections.abc import Callable

from rvggt_jax import attention_backends
from rvggt_jax.config import ATTENTION, CACHE_DTYPES, DEFAULT_CAPACITY, DTYPES, StreamOptions
from rvggt_jax.errors import UserError
from rvggt_jax.retrieval import POLICIES, THRESHOLDS, RetrievalConfig
from rvggt_jax.spatial import SpatialConfig


class InputPath(str):
    """The parsed value of a flag that names a file the command reads (`type=InputPath`).

    The mark travels with the value, so `input_paths` finds every input of any command,
    including flags added later, and no output may ever be written over one of them.
    """


def input_paths(args: argparse.Namespace) -> list[str]:
    """Every file or folder the parsed command line names as an input."""
    found = []
    for value in vars(args).values():
        for v in value if isinstance(value, list | tuple) else (value,):
            if isinstance(v, InputPath):
                found.append(str(v))
    return found


def parse_size(text: str) -> tuple[int | None, int]:
    """'HxW' -> (H, W); a single number 'W' -> (None, W): the width, the height following
    the input's aspect ratio as the official preprocessing does."""
    parts = str(text).lower().split("x")
    try:
        values = [int(p) for p in parts]
    except ValueError:
        raise UserError(f"--size must be HxW or W (whole numbers), got {text!r}") from None
    if len(values) not in (1, 2) or any(v <= 0 for v in values):
        raise UserError(f"--size must be HxW or W with positive sides, got {text!r}")
    return (None, values[0]) if len(values) == 1 else (values[0], values[1])


def exact_size(text: str) -> tuple[int, int]:
    """'HxW' -> (H, W), both sides required."""
    h, w = parse_size(text)
    if h is None:
        raise UserError(f"--size needs both sides here (HxW), got {text!r}")
    return h, w


def add_size_argument(parser: argparse.ArgumentParser, default: str | None, help: str) -> None:
    parser.add_argument("--size", default=default, help=help)


def deprecated_alias(parser: argparse.ArgumentParser, flag: str, to_size: Callable[[str], str]) -> None:
    """Keeps an old frame-size flag working for one release: it fills --size and says so."""

    class Alias(argparse.Action):
        def __call__(self, p, namespace, value, option_string=None):
            print(f"warning: {flag} is deprecated; use --size {to_size(value)}", file=sys.stderr)
            namespace.size = to_size(value)

    parser.add_argument(flag, action=Alias, help=argparse.SUPPRESS)


def add_stream_arguments(
    parser: argparse.ArgumentParser,
    *,
    capacity: int | None = DEFAULT_CAPACITY,
    bounded: bool = True,
    dtype: str = "auto",
    policy: str = "segment",
    many_policies: bool = False,
    capacity_help: str | None = None,
) -> None:
    """The retrieval and memory options, with this entry point's defaults.

    capacity None means "one slot per frame" (nothing is ever evicted) unless
    `capacity_help` says otherwise; `bounded` is the default of the memory bound
    (`--no-bound` / `--bound` flip it).
    """
    g = parser.add_argument_group("retrieval and memory")
    if many_policies:
        g.add_argument("--policy", nargs="+", default=[policy], choices=POLICIES, help=f"policies (default {policy})")
    else:
        g.add_argument("--policy", default=policy, help=f"history selection: {', '.join(POLICIES)} (default {policy})")
    paper = RetrievalConfig()  # the paper's reconstruction setting
    g.add_argument(
        "--top-k", type=int, default=paper.top_k, help=f"retrieved frames beyond the anchors (default {paper.top_k})"
    )
    g.add_argument(
        "--anchor", type=int, default=paper.anchor, help=f"anchor frames always attended (default {paper.anchor})"
    )
    g.add_argument(
        "--threshold",
        default=paper.threshold,
        help=f"segment threshold: {', '.join(THRESHOLDS)} (default {paper.threshold})",
    )
    g.add_argument(
        "--capacity",
        type=int,
        default=capacity,
        help=capacity_help
        or (
            "history slots kept on the device"
            + (f" (default {capacity}; the run prints a slot's size)" if capacity else " (default: one per frame)")
        ),
    )
    if bounded:
        g.add_argument(
            "--no-bound",
            dest="bounded",
            action="store_false",
            help="fail when the slots are full instead of thinning the memory",
        )
    else:
        g.add_argument(
            "--bound",
            dest="bounded",
            action="store_true",
            help="thin a full memory instead of failing (needs --capacity)",
        )
    g.add_argument(
        "--pose-aware",
        nargs="?",
        const="on",
        default="off",
        choices=("on", "off"),
        help="periodic pose-aware compression every 200 frames (default off, as the paper's runs)",
    )
    g.add_argument(
        "--pose-reading",
        choices=("reference", "camera"),
        default="reference",
        help="how the spatial memory reads the pose vector (default: as the official code)",
    )
    g.add_argument(
        "--dtype", choices=("auto", *DTYPES), default=dtype, help="auto: bfloat16 on an accelerator, float32 on the CPU"
    )
    g.add_argument(
        "--cache-dtype",
        choices=CACHE_DTYPES,
        default=None,
        help="how the history's K/V are stored (default: the --dtype): bfloat16 halves a float32 slot, "
        "int8 (a scale per token and head) takes 0.27 of it; the retrieval is unaffected",
    )
    g.add_argument(
        "--attention",
        choices=ATTENTION,
        default="auto",
        help=attention_backends.help_text(),
    )


def resolve_dtype(name: str) -> str:
    """'auto' -> bfloat16 on an accelerator, float32 on the CPU."""
    if name != "auto":
        return name
    import jax

    return "float32" if jax.default_backend() == "cpu" else "bfloat16"


def as_flag(message: str) -> str:
    """A config field's message in the command line's words: "top_k must..." -> "--top-k must..."."""
    field = message.split(" ", 1)[0]
    return f"--{field.replace('_', '-')}{message[len(field) :]}" if field.isidentifier() else message


def stream_options(args: argparse.Namespace, policy: str | None = None, capacity_known: bool = True) -> StreamOptions:
    """The `StreamOptions` of parsed arguments (`policy` overrides a multi-policy flag;
    `capacity_known` False: the capacity comes from a saved state, not the flags).

    Raises UserError with one line for options that cannot work together.
    """
    policy = policy or (args.policy[0] if isinstance(args.policy, list) else args.policy)
    try:  # RetrievalConfig checks its fields; its message names them as the flags do
        retrieval = RetrievalConfig(policy=policy, top_k=args.top_k, anchor=args.anchor, threshold=args.threshold)
    except ValueError as e:
        raise UserError(as_flag(str(e))) from None
    if args.capacity is not None:
        if args.capacity < 1 or (policy != "full" and args.capacity < retrieval.budget):
            raise UserError(
                f"--capacity {args.capacity} is below the budget of {retrieval.budget} frames (anchor + top-k)"
            )
    elif args.bounded and capacity_known:
        raise UserError("a bounded memory needs --capacity")
    spatial = SpatialConfig(pose_aware=args.pose_aware == "on", pose_reading=args.pose_reading)
    return StreamOptions(
        dtype=resolve_dtype(args.dtype),
        retrieval=retrieval,
        spatial=spatial,
        bounded=bool(args.bounded),
        attention=getattr(args, "attention", "auto"),
        cache_dtype=getattr(args, "cache_dtype", None),
    )
