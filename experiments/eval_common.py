"""Shared command line, model loading and result tables of the eval_* scripts."""

import argparse
import json
import platform
import time
from pathlib import Path

from rvggt_jax.retrieval import POLICIES


def parser(description, datasets, default_frames):
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--dataset", required=True, choices=datasets)
    ap.add_argument("--root", required=True, help="dataset root (see rvggt_jax/eval/datasets.py for the layout)")
    ap.add_argument("--weights", required=True,
                    help="converted or official checkpoint, or 'random' (seeded random weights of --config, "
                         "default the full-size model: a smoke run, no accuracy meaning)")
    ap.add_argument("--config", default=None, help="model config JSON (non-standard checkpoints only)")
    ap.add_argument("--frames", type=int, nargs="+", default=default_frames, help="sequence lengths to evaluate")
    ap.add_argument("--policy", nargs="+", default=["segment"], choices=POLICIES)
    ap.add_argument("--top-k", type=int, default=47)
    ap.add_argument("--anchor", type=int, default=1)
    ap.add_argument("--threshold", default="mean+0.3std")
    ap.add_argument("--pose-aware", action="store_true", help="periodic pose-aware compression")
    ap.add_argument("--capacity", type=int, default=None, help="history slots (default: all frames, bounded off)")
    ap.add_argument("--dtype", default="auto", choices=("auto", "float32", "bfloat16"))
    ap.add_argument("--chunk", type=int, default=16)
    ap.add_argument("--max-sequences", type=int, default=None, help="only the first N sequences (smoke runs)")
    ap.add_argument("--out", required=True, help="output folder for results.json and results.md")
    return ap


def load_model(args):
    import jax

    import rvggt_jax

    cfg = rvggt_jax.ModelConfig.from_json(args.config) if args.config else None
    if args.weights == "random":
        cfg = cfg or rvggt_jax.ModelConfig.streamvggt()
        print("random weights: the numbers below say the harness runs, nothing about accuracy", flush=True)
        return cfg, rvggt_jax.init_params(cfg, jax.random.PRNGKey(0))
    return rvggt_jax.load(args.weights, cfg)


def options_for(args, policy):
    import jax

    import rvggt_jax
    from rvggt_jax.retrieval import RetrievalConfig
    from rvggt_jax.spatial import SpatialConfig

    dtype = args.dtype if args.dtype != "auto" else ("float32" if jax.default_backend() == "cpu" else "bfloat16")
    return rvggt_jax.StreamOptions(
        dtype=dtype,
        retrieval=RetrievalConfig(policy=policy, top_k=args.top_k, anchor=args.anchor, threshold=args.threshold),
        spatial=SpatialConfig(pose_aware=args.pose_aware),
        bounded=args.capacity is not None)


def write_results(args, results, table_md):
    import jax

    from rvggt_jax.files import atomic_write

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    record = {"args": {k: v for k, v in vars(args).items()}, "device": str(jax.devices()[0]),
              "jax": jax.__version__, "python": platform.python_version(), "time": time.strftime("%Y-%m-%d %H:%M:%S"),
              "results": results}
    atomic_write(out / "results.json", json.dumps(record, indent=1))
    atomic_write(out / "results.md", table_md)
    print(table_md)
    print(f"wrote {out / 'results.json'} and {out / 'results.md'}")


def markdown_table(title, row_names, lengths, columns, cell):
    """Paper layout: one row per method, a column group per sequence length."""
    head = "| method | " + " | ".join(f"{n} frames: " + " / ".join(columns) for n in lengths) + " |"
    sep = "|---|" + "---|" * len(lengths)
    rows = [f"| {r} | " + " | ".join(cell(r, n) for n in lengths) + " |" for r in row_names]
    return f"## {title}\n\n" + "\n".join([head, sep, *rows]) + "\n"


def run_grid(args, sequences_for, keep, evaluate, summarize):
    """Every policy x sequence length x sequence: stream, score, average.

    Args:
      sequences_for: n -> list of dataset sequences of at most n frames.
      keep: model outputs the metric needs.
      evaluate: (outputs, truth) -> (metrics dict, one-line summary), or None to skip.
      summarize: list of per-sequence metric dicts -> the mean dict.
    Returns:
      {policy: {str(n): {"mean": ..., "sequences": {name: metrics}}}}
    """
    from rvggt_jax.eval.runner import stream_sequence

    cfg, params = load_model(args)
    results = {}
    for policy in args.policy:
        options = options_for(args, policy)
        for n in args.frames:
            per_seq = {}
            for seq in sequences_for(n)[:args.max_sequences]:
                out, truth, _ = stream_sequence(params, cfg, options, seq, args.capacity, args.chunk, keep=keep)
                scored = evaluate(out, truth)
                if scored is None:
                    print(f"{policy} {n} {seq.name}: skipped", flush=True)
                    continue
                per_seq[seq.name], line = scored
                print(f"{policy} {n} {seq.name}: {line}", flush=True)
            results.setdefault(policy, {})[str(n)] = {"mean": summarize(list(per_seq.values())), "sequences": per_seq}
    return results
