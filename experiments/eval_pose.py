"""Camera pose on TUM-dynamics / Sintel (ATE, RPE trans, RPE rot) for any policy and budget.

  python -m experiments.eval_pose --dataset tum --root data/long_tum_dynamic_s1 \
      --weights streamvggt.safetensors --frames 50 200 500 1000 --top-k 46 --out results/pose_tum

By default the predicted world-to-camera extrinsics are read as camera-to-world, as the
official evaluation does (so the numbers match the published ones); `--reading
corrected` inverts them first. Sim(3) Umeyama alignment; plain mean over sequences.
"""

import sys

import numpy as np

from rvggt_jax.arguments import parse_size
from rvggt_jax.eval.harness import markdown_table, parser, run_and_report, with_old_size_flag


def main(argv: list[str] | None = None) -> None:
    ap = parser(
        __doc__.splitlines()[0],
        ("tum", "sintel-pose"),
        [90],
        "518",
        "model input width W (--size W; official: 518; the height follows the aspect ratio)",
    )
    ap.add_argument("--reading", default="official", choices=("official", "corrected"))
    with_old_size_flag(ap, "--width", str)
    args = ap.parse_args(argv)
    height, width = parse_size(args.size)
    if height is not None:
        ap.error("the pose loaders take the width only: --size W")
    from rvggt_jax.eval import datasets
    from rvggt_jax.eval.pose_metrics import pose_metrics

    loader = datasets.DATASETS[args.dataset][1]
    keys = ("ate", "rpe_trans", "rpe_rot")

    def evaluate(out, truth: list[dict]) -> tuple[dict, str] | None:
        try:
            m = pose_metrics(out["pose_enc"], np.stack([t["c2w"] for t in truth]), reading=args.reading)
        except (ValueError, np.linalg.LinAlgError):  # degenerate trajectories: the official run skips them too
            return None
        return {k: m[k] for k in keys}, f"ATE {m['ate']:.4f} RPE-t {m['rpe_trans']:.4f} RPE-r {m['rpe_rot']:.3f}"

    def table(results: dict) -> str:
        return markdown_table(
            f"Camera pose, {args.dataset}, {args.reading} reading (ATE / RPE-t / RPE-r)",
            list(results),
            args.frames,
            ["ATE", "RPE-t", "RPE-r"],
            lambda r, n: " / ".join(f"{results[r][str(n)]['mean'][k]:.4f}" for k in ("ate", "rpe_trans", "rpe_rot")),
        )

    run_and_report(
        args,
        lambda n: loader(args.root, max_frames=n, width=width),
        ("pose_enc",),
        evaluate,
        lambda rows: {k: float(np.mean([r[k] for r in rows])) if rows else float("nan") for k in keys},
        table,
    )


if __name__ == "__main__":
    sys.exit(main())
