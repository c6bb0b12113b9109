"""The history attention's backends, one table: what each is, where it runs, in which
dtypes, and how it is differentiated. The CLI's --attention help, `resolve_backend`'s
refusals, the gradient routing of `nn.history_attention` and the README's list are all
read from `BACKEND_TABLE`.
"""

import dataclasses


@dataclasses.dataclass(frozen=True)
class BackendInfo:
    """name: the --attention value.
    description: one line, as the CLI's help shows it.
    platforms: where it runs (JAX's platform names); None: wherever JAX runs.
    dtypes: the compute dtypes it runs in; None: every one the stream has.
    gradient: "native" (JAX differentiates its own computation) or "reference" (a
      forward-only kernel: the xla form's VJP runs backward, the same function up to
      float summation order).
    refusal: the one line a run elsewhere gets ({platform}: the run's).
    """

    name: str
    description: str
    platforms: tuple[str, ...] | None = None
    dtypes: tuple[str, ...] | None = None
    gradient: str = "native"
    refusal: str = ""


BACKEND_TABLE: tuple[BackendInfo, ...] = (
    BackendInfo("xla", "materialised logits: the reference"),
    BackendInfo("blocked", "online softmax over blocks of frames", gradient="reference"),
    BackendInfo(
        "cpu-flash",
        "C++ kernel, CPU, built on first use",
        platforms=("cpu",),
        gradient="reference",
        refusal="attention 'cpu-flash' is a CPU kernel; this run is on {platform}",
    ),
    BackendInfo(
        "cudnn",
        "fused, NVIDIA GPU, bfloat16",
        platforms=("gpu",),
        dtypes=("bfloat16",),
        refusal="attention 'cudnn' needs an NVIDIA GPU; this run is on {platform}",
    ),
    BackendInfo("dpa", "the cudnn call on XLA's own code"),
    BackendInfo(
        "pallas",
        "our Pallas/Triton kernel, NVIDIA GPU",
        platforms=("gpu",),
        gradient="reference",
        refusal="attention 'pallas' is a Triton kernel for NVIDIA GPUs; this run is on {platform} "
        "(pallas-interpret runs it anywhere, slowly)",
    ),
    BackendInfo(
        "splash",
        "Pallas splash attention, TPU",
        platforms=("tpu",),
        gradient="reference",
        refusal="attention 'splash' is a TPU kernel; this run is on {platform} (splash-interpret runs it anywhere, "
        "slowly)",
    ),
    BackendInfo(
        "pallas-interpret", "the pallas kernel interpreted: anywhere, slowly, for checks", gradient="reference"
    ),
    BackendInfo(
        "splash-interpret", "the splash kernel interpreted: anywhere, slowly, for checks", gradient="reference"
    ),
)
BY_NAME = {b.name: b for b in BACKEND_TABLE}
AUTO = (
    "on the CPU the fastest of cpu-flash, blocked and xla, timed on this run's shapes once per machine "
    "(cached), xla on accelerators"
)


def help_text() -> str:
    """--attention's help: every backend's line, and what auto does."""
    return "history attention: " + "; ".join(f"{b.name} ({b.description})" for b in BACKEND_TABLE) + f"; auto = {AUTO}"
