"""What every evaluation script shares: its command line, the model, the stream over
one sequence, the (policy x length x sequence) grid and the result files."""

import argparse
import json
import platform
import shutil
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import numpy as np

from rvggt_jax import processes
from rvggt_jax.arguments import add_size_argument, add_stream_arguments, deprecated_alias, stream_options
from rvggt_jax.config import EVAL_CHUNK, ModelConfig, StreamOptions
from rvggt_jax.driver import Chunking, stream_all
from rvggt_jax.files import atomic_write


def parser(
    description: str, datasets: Sequence[str], default_frames: list[int], size_default: str, size_help: str
) -> argparse.ArgumentParser:
    """The shared command line of the eval_* scripts (their own flags are added after)."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--dataset", required=True, choices=datasets)
    ap.add_argument("--root", required=True, help="dataset root (see rvggt_jax/eval/datasets.py for the layout)")
    ap.add_argument(
        "--weights",
        required=True,
        help="converted or official checkpoint, or 'random' (seeded random weights of --config, "
        "default the full-size model: a smoke run, no accuracy meaning)",
    )
    ap.add_argument("--config", default=None, help="model config: a preset name or JSON (non-standard checkpoints)")
    ap.add_argument("--frames", type=int, nargs="+", default=default_frames, help="sequence lengths to evaluate")
    add_stream_arguments(ap, capacity=None, bounded=False, many_policies=True)
    add_size_argument(ap, size_default, size_help)
    ap.add_argument(
        "--chunk", type=int, default=EVAL_CHUNK, help=f"frames per compiled scan call (default {EVAL_CHUNK})"
    )
    ap.add_argument("--max-sequences", type=int, default=None, help="only the first N sequences (smoke runs)")
    ap.add_argument("--out", required=True, help="output folder for results.json and results.md")
    processes.add_process_arguments(ap)
    return ap


def with_old_size_flag(
    ap: argparse.ArgumentParser, flag: str, to_size: Callable[[str], str]
) -> argparse.ArgumentParser:
    """Keeps a script's former frame-size flag working for one release."""
    deprecated_alias(ap, flag, to_size)
    return ap


def load_model(args: argparse.Namespace) -> tuple[ModelConfig, dict]:
    """(config, params) from --weights / --config ('random': seeded random weights)."""
    import jax

    import rvggt_jax
    from rvggt_jax.presets import resolve_config

    cfg = resolve_config(args.config) if args.config else None
    if args.weights == "random":
        cfg = cfg or rvggt_jax.ModelConfig.streamvggt()
        print("random weights: the numbers below say the harness runs, nothing about accuracy", flush=True)
        return cfg, rvggt_jax.init_params(cfg, jax.random.PRNGKey(0))
    return rvggt_jax.load(args.weights, cfg)


def stream_sequence(
    params: dict,
    cfg: ModelConfig,
    options: StreamOptions,
    sequence: Iterable[dict],
    capacity: int | None = None,
    chunk: int = EVAL_CHUNK,
    keep: Sequence[str] = ("pose_enc", "depth", "world_points"),
) -> tuple[dict, list, np.ndarray]:
    """Streams one evaluation sequence and keeps what the metrics need.

    Args:
      sequence: a `datasets.Sequence` (yields dicts with an "image" and ground truth).
      capacity: history slots (default: the sequence length, i.e. nothing is evicted,
        as the official runs keep every frame).
      keep: model outputs to return.
    Returns:
      (outputs: `FrameOutputs` of NumPy [T, ...] (the kept fields), ground truth list of per-frame dicts without
      the image, selected [T, N] history frame numbers).
    """
    truth = []

    def image_of(frame):
        image = frame.pop("image")
        truth.append(frame)
        return image

    _, outputs = stream_all(
        params,
        iter(sequence),
        cfg=cfg,
        options=options,
        capacity=capacity or sequence.num_frames,
        chunking=Chunking(chunk=chunk, image_of=image_of, keep=(*keep, "selected")),
    )
    return outputs.replace(selected=None), truth, outputs.selected


def write_results(args: argparse.Namespace, results: dict, table_md: str) -> None:
    import jax

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    record = {
        "args": {k: v for k, v in vars(args).items() if k not in processes.PROCESS_FLAGS},
        "processes": jax.process_count(),
        "device": str(jax.devices()[0]),
        "jax": jax.__version__,
        "python": platform.python_version(),
        "time": time.strftime("%Y-%m-%d %H:%M:%S"),
        "results": results,
    }
    atomic_write(out / "results.json", json.dumps(record, indent=1))
    atomic_write(out / "results.md", table_md)
    print(table_md)
    print(f"wrote {out / 'results.json'} and {out / 'results.md'}")


def markdown_table(
    title: str,
    row_names: Sequence[str],
    lengths: Sequence[int],
    columns: Sequence[str],
    cell: Callable[[str, int], str],
) -> str:
    """Paper layout: one row per method, a column group per sequence length."""
    head = "| method | " + " | ".join(f"{n} frames: " + " / ".join(columns) for n in lengths) + " |"
    sep = "|---|" + "---|" * len(lengths)
    rows = [f"| {r} | " + " | ".join(cell(r, n) for n in lengths) + " |" for r in row_names]
    return f"## {title}\n\n" + "\n".join([head, sep, *rows]) + "\n"


def run_grid(
    args: argparse.Namespace, sequences_for: Callable, keep: Sequence[str], evaluate: Callable, summarize: Callable
) -> dict | None:
    """Every policy x sequence length x sequence: stream, score, average.

    The grid's cells are listed in one fixed order; as one of N processes (the
    --coordinator/--num-processes/--process-id or --cluster flags), process i scores the
    i-th of N contiguous, near-equal runs of them (cells of one policy and length are
    neighbours, so each process compiles as few stream programs as it can; the runs are
    equal in cells, not in frames, so with several lengths the last process streams the
    longest) and process 0 gathers every cell's score through files in OUT/.grid/.
    Every score goes through JSON before it is averaged, alone or not, so the results are
    the same bits whatever the number of processes.

    Args:
      sequences_for: n -> list of dataset sequences of at most n frames.
      keep: model outputs the metric needs.
      evaluate: (outputs, truth) -> (metrics dict, one-line summary), or None to skip.
      summarize: list of per-sequence metric dicts -> the mean dict.
    Returns:
      on process 0 {policy: {str(n): {"mean": ..., "sequences": {name: metrics}}}}, None
      on the others.
    """
    process, count = processes.join(args)  # before anything touches a JAX backend
    cells = [
        (policy, n, seq)
        for policy in args.policy
        for n in args.frames
        for seq in sequences_for(n)[: args.max_sequences]
    ]
    cfg, params = load_model(args)
    mine = {}
    for policy, n, seq in _share(cells, process, count):
        options = stream_options(args, policy)
        out, truth, _ = stream_sequence(params, cfg, options, seq, args.capacity, args.chunk, keep=keep)
        scored = evaluate(out, truth)
        mine[_cell_key(policy, n, seq.name)] = None if scored is None else json.loads(json.dumps(scored[0]))
        print(f"{policy} {n} {seq.name}: {'skipped' if scored is None else scored[1]}", flush=True)
    scores = _gather(mine, Path(args.out), process, count)
    if scores is None:
        return None
    per_seq = {(policy, n): {} for policy in args.policy for n in args.frames}
    for policy, n, seq in cells:
        score = scores[_cell_key(policy, n, seq.name)]
        if score is not None:
            per_seq[policy, n][seq.name] = score
    results = {}
    for (policy, n), rows in per_seq.items():
        results.setdefault(policy, {})[str(n)] = {"mean": summarize(list(rows.values())), "sequences": rows}
    return results


def _share(cells: list, process: int, count: int) -> list:
    """Process `process`'s contiguous run of `cells` (of `count` runs whose sizes differ
    by at most one)."""
    size, extra = divmod(len(cells), count)
    start = process * size + min(process, extra)
    return cells[start : start + size + (process < extra)]


def _cell_key(policy: str, n: int, name: str) -> str:
    return json.dumps([policy, n, name])


def _gather(mine: dict, out: Path, process: int, count: int) -> dict | None:
    """Every process's cell scores on process 0 (None on the others)."""
    if count == 1:
        return mine
    shared = out / ".grid"
    shared.mkdir(parents=True, exist_ok=True)
    atomic_write(shared / f"process-{process}.json", json.dumps(mine))
    processes.barrier("rvggt-grid-scored")
    if process != 0:
        return None
    scores = {}
    for i in range(count):
        scores.update(json.loads((shared / f"process-{i}.json").read_text()))
    return scores


def run_and_report(
    args: argparse.Namespace,
    sequences_for: Callable,
    keep: Sequence[str],
    evaluate: Callable,
    summarize: Callable,
    table: Callable[[dict], str],
) -> None:
    """`run_grid`, then results.json / results.md from process 0 (`table`: results -> the
    paper-layout markdown), then every process leaves together."""
    from rvggt_jax.errors import UserError
    from rvggt_jax.eval.datasets import DatasetError

    try:
        results = run_grid(args, sequences_for, keep, evaluate, summarize)
    except (UserError, DatasetError) as e:
        raise SystemExit(f"error: {e}") from None
    if results is not None:
        write_results(args, results, table(results))
        shutil.rmtree(Path(args.out) / ".grid", ignore_errors=True)
    processes.leave()
