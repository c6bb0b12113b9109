"""Video depth on Bonn / KITTI / Sintel (Abs Rel, delta < 1.25) for any policy and budget.

  python -m experiments.eval_depth --dataset bonn --root data/long_bonn_s1 \
      --weights streamvggt.safetensors --frames 200 300 400 500 --top-k 46 --out results/depth_bonn

Prediction = the depth head, resized to the GT size with bicubic interpolation; one
alignment per sequence (default `scale`, as the published runs); across sequences the
metrics are averaged with weights = valid pixels (official).
"""

import sys

import cv2
import numpy as np

from rvggt_jax.arguments import parse_size
from rvggt_jax.eval.harness import markdown_table, parser, run_and_report, with_old_size_flag

MAX_DEPTH = {"bonn": 70.0, "sintel-depth": 70.0, "kitti": 80.0}


def main(argv: list[str] | None = None) -> None:
    ap = parser(
        __doc__.splitlines()[0],
        ("bonn", "kitti", "sintel-depth"),
        [200],
        "518",
        "model input long side L (--size L; official: 518; the other side follows the aspect ratio)",
    )
    ap.add_argument("--align", default="scale", choices=("scale", "scale&shift", "metric"))
    with_old_size_flag(ap, "--long-side", str)
    args = ap.parse_args(argv)
    height, long_side = parse_size(args.size)
    if height is not None:
        ap.error("the depth loaders take the long side only: --size L")
    from rvggt_jax.eval import datasets
    from rvggt_jax.eval.depth_metrics import depth_metrics, pooled

    loader = datasets.DATASETS[args.dataset][1]
    clip = 70.0 if args.dataset == "sintel-depth" else None

    def evaluate(out, truth: list[dict]) -> tuple[dict, str] | None:
        gt = np.stack([t["depth"] for t in truth])
        pred = np.stack(
            [cv2.resize(d[..., 0], (gt.shape[2], gt.shape[1]), interpolation=cv2.INTER_CUBIC) for d in out["depth"]]
        )
        m = depth_metrics(pred, gt, MAX_DEPTH[args.dataset], args.align, clip)
        return m, f"AbsRel {m['Abs Rel']:.4f} d<1.25 {m['δ < 1.25']:.4f}"

    def table(results: dict) -> str:
        return markdown_table(
            f"Video depth, {args.dataset}, {args.align} alignment (Abs Rel / δ<1.25)",
            list(results),
            args.frames,
            ["Abs Rel", "δ<1.25"],
            lambda r, n: " / ".join(f"{results[r][str(n)]['mean'][k]:.4f}" for k in ("Abs Rel", "δ < 1.25")),
        )

    run_and_report(
        args, lambda n: loader(args.root, max_frames=n, long_side=long_side), ("depth",), evaluate, pooled, table
    )


if __name__ == "__main__":
    sys.exit(main())
