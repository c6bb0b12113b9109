"""3D reconstruction on 7-Scenes / NRGBD (Acc, Comp, NC) for any policy and budget.

  python -m experiments.eval_recon --dataset 7scenes --root data/7scenes \
      --weights streamvggt.safetensors --frames 200 300 400 500 \
      --policy segment window uniform random --out results/recon_7scenes

Prediction = the point head's world points (no confidence filtering); metrics as the
official evaluation (rvggt_jax/eval/recon_metrics.py); the mean over sequences.
"""

import sys

import numpy as np

from rvggt_jax.arguments import exact_size
from rvggt_jax.eval.harness import markdown_table, parser, run_and_report, with_old_size_flag

KEYS = ("acc", "acc_med", "comp", "comp_med", "nc1", "nc2", "nc1_med", "nc2_med", "nc", "nc_med")


def main(argv: list[str] | None = None) -> None:
    ap = parser(__doc__.splitlines()[0], ("7scenes", "nrgbd"), [200], "392x518", "model input HxW (official: 392x518)")
    with_old_size_flag(ap, "--resolution", lambda wxh: "x".join(reversed(wxh.lower().split("x"))))
    args = ap.parse_args(argv)
    from rvggt_jax.eval import datasets
    from rvggt_jax.eval.recon_metrics import reconstruction_metrics

    height, width = exact_size(args.size)
    res = (width, height)  # the loaders take (W, H), as the official code
    loader = datasets.DATASETS[args.dataset][1]

    def evaluate(out, truth: list[dict]) -> tuple[dict, str] | None:
        m = reconstruction_metrics(
            np.stack([t["c2w"] for t in truth]),
            np.stack([t["pts3d"] for t in truth]),
            np.stack([t["valid"] for t in truth]),
            out["world_points"],
        )
        return (
            {k: m[k] for k in KEYS} | {"frames": len(truth)},
            f"Acc {m['acc']:.4f} Comp {m['comp']:.4f} NC {m['nc']:.4f}",
        )

    def table(results: dict) -> str:
        return markdown_table(
            f"3D reconstruction, {args.dataset} (Acc / Comp / NC)",
            list(results),
            args.frames,
            ["Acc", "Comp", "NC"],
            lambda r, n: " / ".join(f"{results[r][str(n)]['mean'][k]:.4f}" for k in ("acc", "comp", "nc")),
        )

    run_and_report(
        args,
        lambda n: loader(args.root, max_frames=n, resolution=res),
        ("world_points",),
        evaluate,
        lambda rows: {k: float(np.mean([r[k] for r in rows])) for k in KEYS},
        table,
    )


if __name__ == "__main__":
    sys.exit(main())
