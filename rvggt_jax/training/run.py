"""A training run in a folder: `train(...)` steps, logs, checkpoints and exports.

OUT/checkpoint.npz   the latest state (every `checkpoint_every` steps, at the end, and
                     when a signal stops the run); a run started again in OUT resumes it
OUT/log.jsonl        one JSON line per logged step: step, loss terms, lr, s/step
OUT/loss.png         the loss curves (total and each term, log scale)
OUT/model.safetensors  the parameters as a converted checkpoint (`--weights OUT/model.safetensors`)
"""

import dataclasses
import json
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import jax
import numpy as np

from rvggt_jax import files, reading
from rvggt_jax.config import ModelConfig
from rvggt_jax.data.clips import RECORD_DEFAULTS, Dataset
from rvggt_jax.errors import UserError
from rvggt_jax.training import checkpoints
from rvggt_jax.training.trainer import TrainConfig, Trainer, TrainState, init_state, schedule

STOP_SIGNALS = tuple(
    getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP", "SIGUSR1", "SIGUSR2", "SIGXCPU") if hasattr(signal, n)
)


class _Stop:
    """The first stop signal asks the loop to end after the step in flight (a checkpoint
    is then saved); the signal number gives the exit code 128 + n."""

    def __init__(self):
        self.signum: int | None = None
        self._previous = {}
        if threading.current_thread() is threading.main_thread():
            taken = [s for s in STOP_SIGNALS if signal.getsignal(s) is not signal.SIG_IGN]
            self._previous = {s: signal.signal(s, self._handle) for s in taken}

    def _handle(self, signum, frame):
        if self.signum is None:
            self.signum = signum
            print(f"\n{signal.Signals(signum).name}: stopping after this step and saving a checkpoint", file=sys.stderr)

    def restore(self):
        for s, handler in self._previous.items():
            signal.signal(s, handler)


@dataclasses.dataclass
class RunResult:
    """What a run did: the final state, the step it started from, and the signal that
    stopped it (None: it reached its last step)."""

    state: TrainState
    started_at: int
    signum: int | None


@dataclasses.dataclass(frozen=True)
class RunPlan:
    """How far a run goes this time and what it leaves on the way.

    Attributes:
      until: stop at this step (default: the whole run, `TrainConfig.steps`).
      checkpoint_every, log_every: steps between checkpoints and between log lines.
      progress: where the progress lines go (default stderr).
      export_dtype: model.safetensors's dtype, "float32" or "float16".
    """

    until: int | None = None
    checkpoint_every: int = 200
    log_every: int = 10
    progress: Callable[[str], None] | None = None
    export_dtype: str = "float32"


def train(
    out: str | Path,
    cfg: ModelConfig,
    tc: TrainConfig,
    dataset: Dataset,
    params,
    data_meta: dict,
    plan: RunPlan = RunPlan(),
) -> RunResult:
    """Trains in `out` (resuming its checkpoint when there is one) up to step
    `plan.until`. `params` start a new run (ignored when resuming); `data_meta` describes
    the dataset in the checkpoint and the export (a resume must match it: `_same_run`)."""
    until, checkpoint_every, log_every = plan.until, plan.checkpoint_every, plan.log_every
    progress, export_dtype = plan.progress, plan.export_dtype
    out = Path(out)
    files.make_dirs(out)
    ckpt = out / "checkpoint.npz"
    trainer = Trainer(cfg, tc, dataset)
    meta = {"model": cfg.to_dict(), "train": dataclasses.asdict(tc), "data": data_meta}
    fresh = init_state(tc, params)
    if ckpt.exists():
        state, saved = checkpoints.load(ckpt, fresh)
        if not _same_run(saved, meta):
            raise UserError(f"{ckpt} was saved by a run of another model, training config or data; use another --out")
        _truncate_log(out / "log.jsonl", int(state.step))
    else:
        state = fresh
    start = int(state.step)
    until = tc.steps if until is None else min(until, tc.steps)
    state = trainer.place(state)
    lr = schedule(tc)
    stop = _Stop()
    say = progress or (lambda line: print(line, file=sys.stderr, flush=True))
    t_last, n_last = time.perf_counter(), start
    try:
        for state_n, terms in trainer.run(state, until):
            state = state_n
            n = int(state.step)
            if n % log_every == 0 or n == until or stop.signum is not None:
                values = {k: float(v) for k, v in dataclasses.asdict(jax.device_get(terms)).items()}
                now = time.perf_counter()
                per_step = (now - t_last) / max(n - n_last, 1)
                t_last, n_last = now, n
                record = {"step": n, **values, "lr": float(lr(n - 1)), "s_per_step": per_step}
                with open(out / "log.jsonl", "a") as f:
                    f.write(json.dumps(record) + "\n")
                eta = time.strftime("%H:%M:%S", time.gmtime(per_step * (until - n)))
                say(
                    f"step {n}/{until}  loss {values['total']:.4f} (camera {values['camera']:.4f} depth "
                    f"{values['depth']:.4f} points {values['points']:.4f})  {per_step:.2f} s/step  ETA {eta}"
                )
            if n % checkpoint_every == 0 or n == until or stop.signum is not None:
                checkpoints.save(ckpt, state, meta)
                plot_losses(out / "log.jsonl", out / "loss.png")
            if stop.signum is not None:
                break
    finally:
        stop.restore()
    if int(state.step) >= tc.steps or stop.signum is None:
        export_weights(out / "model.safetensors", cfg, jax.device_get(state.params), export_dtype, meta)
    return RunResult(state, start, stop.signum)


def _same_run(saved: dict, meta: dict) -> bool:
    """Whether a checkpoint's record (`saved`) is this command's (`meta`): the same model,
    training config and data. A field or key added since the checkpoint was saved counts
    at its default, the value that run had (TrainConfig's, `clips.RECORD_DEFAULTS`), so a
    run from before a new option resumes under the same command."""
    if not isinstance(saved, dict):  # a damaged record is another run's, never a crash
        return False
    meta = json.loads(json.dumps(meta))  # tuples as lists, as the checkpoint stores them
    train_defaults = json.loads(json.dumps(dataclasses.asdict(TrainConfig())))
    return (
        saved.get("model") == meta["model"]
        and _with_defaults(saved.get("train"), train_defaults) == meta["train"]
        and _with_defaults(saved.get("data"), RECORD_DEFAULTS) == _with_defaults(meta["data"], RECORD_DEFAULTS)
    )


def _with_defaults(record, defaults: dict):
    """record with the keys it lacks taken from defaults; anything but a dict (no record,
    a damaged one) as it is, which then matches no command's."""
    return {**defaults, **record} if isinstance(record, dict) else record


def _truncate_log(path: Path, step: int) -> None:
    """Keeps the log's lines up to `step` (a resumed run rewrites what came after)."""
    if not path.exists():
        return
    lines = reading.read_text(path, "training log").splitlines()
    kept = [ln for ln in lines if ln.strip() and json.loads(ln).get("step", 0) <= step]
    files.atomic_write(path, "".join(ln + "\n" for ln in kept))


def export_weights(path: Path, cfg: ModelConfig, params, dtype: str, meta: dict) -> None:
    """params as a converted checkpoint (`weights_convert`'s format) in float32 or float16."""
    from rvggt_jax.porting.convert import write_converted

    write_converted(path, cfg, params, np.dtype(dtype), {"training": json.dumps(meta)})


PLOT_SIZE = (480, 800)
COLOURS = {"total": (0, 0, 0), "camera": (200, 60, 0), "depth": (0, 140, 0), "points": (0, 0, 200)}


def plot_losses(log: Path, png: Path) -> None:
    """The log's loss terms against step, log scale, as a PNG (drawn with OpenCV)."""
    rows = [json.loads(ln) for ln in reading.read_text(log, "training log").splitlines() if ln.strip()]
    if len(rows) < 2:
        return
    h, w = PLOT_SIZE
    img = np.full((h, w, 3), 255, np.uint8)
    steps = np.array([r["step"] for r in rows], float)
    series = {k: np.log10(np.maximum([r[k] for r in rows], 1e-6)) for k in COLOURS}
    lo = min(v.min() for v in series.values())
    hi = max(v.max() for v in series.values())
    margin = 50

    def xy(s, v):
        x = margin + (s - steps[0]) / max(steps[-1] - steps[0], 1) * (w - 2 * margin)
        y = h - margin - (v - lo) / max(hi - lo, 1e-9) * (h - 2 * margin)
        return np.stack([x, y], -1).astype(np.int32)

    cv2.rectangle(img, (margin, margin), (w - margin, h - margin), (180, 180, 180), 1)
    for i, (name, colour) in enumerate(COLOURS.items()):
        cv2.polylines(img, [xy(steps, series[name])], False, colour, 2 if name == "total" else 1, cv2.LINE_AA)
        cv2.putText(img, name, (margin + 10 + 110 * i, margin - 15), cv2.FONT_HERSHEY_SIMPLEX, 0.6, colour, 1)
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(img, f"log10 loss {lo:.2f} .. {hi:.2f}", (margin, h - 15), font, 0.5, (0, 0, 0), 1)
    cv2.putText(img, f"step {int(steps[0])} .. {int(steps[-1])}", (w - 250, h - 15), font, 0.5, (0, 0, 0), 1)
    ok, data = cv2.imencode(".png", img)
    files.atomic_write(png, data.tobytes())
