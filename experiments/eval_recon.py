"""3D reconstruction on 7-Scenes / NRGBD (Acc, Comp, NC) for any policy and budget.

  python -m experiments.eval_recon --dataset 7scenes --root data/7scenes \
      --weights streamvggt.safetensors --frames 200 300 400 500 \
      --policy segment window uniform random --out results/recon_7scenes

Prediction = the point head's world points (no confidence filtering); metrics as the
official evaluation (rvggt_jax/eval/recon_metrics.py); the mean over sequences.
"""

import sys

import numpy as np

from experiments.eval_common import load_model, markdown_table, options_for, parser, write_results

KEYS = ("acc", "acc_med", "comp", "comp_med", "nc1", "nc2", "nc1_med", "nc2_med", "nc", "nc_med")


def main(argv=None):
    ap = parser(__doc__.splitlines()[0], ("7scenes", "nrgbd"), [200])
    ap.add_argument("--resolution", default="518x392", help="model input WxH (official: 518x392)")
    args = ap.parse_args(argv)
    from rvggt_jax.eval import datasets
    from rvggt_jax.eval.recon_metrics import reconstruction_metrics
    from rvggt_jax.eval.runner import stream_sequence

    res = tuple(int(v) for v in args.resolution.lower().split("x"))
    cfg, params = load_model(args)
    loader = datasets.DATASETS[args.dataset][1]
    results = {}
    for policy in args.policy:
        options = options_for(args, policy)
        for n in args.frames:
            seqs = loader(args.root, max_frames=n, resolution=res)[:args.max_sequences]
            per_seq = {}
            for seq in seqs:
                out, truth, _ = stream_sequence(params, cfg, options, seq, args.capacity, args.chunk,
                                                keep=("world_points",))
                m = reconstruction_metrics(np.stack([t["c2w"] for t in truth]), np.stack([t["pts3d"] for t in truth]),
                                           np.stack([t["valid"] for t in truth]), out["world_points"])
                per_seq[seq.name] = {k: m[k] for k in KEYS} | {"frames": seq.num_frames}
                print(f"{policy} {n} {seq.name}: Acc {m['acc']:.4f} Comp {m['comp']:.4f} NC {m['nc']:.4f}", flush=True)
            mean = {k: float(np.mean([r[k] for r in per_seq.values()])) for k in KEYS}
            results.setdefault(policy, {})[str(n)] = {"mean": mean, "sequences": per_seq}
    table = markdown_table(f"3D reconstruction, {args.dataset} (Acc / Comp / NC)", list(results), args.frames,
                           ["Acc", "Comp", "NC"],
                           lambda r, n: " / ".join(f"{results[r][str(n)]['mean'][k]:.4f}" for k in ("acc", "comp", "nc")))
    write_results(args, results, table)


if __name__ == "__main__":
    sys.exit(main())
