"""The contrastive joint representation's tables on a split: the classifier's accuracy on aligned and
misaligned pairs (Table 4 of "11-777 Vision Language Navigation R2R": external memory, contrastive alignment
and DAgger), the cosine similarity with the next viewpoint of a correct vs a wrong move (Table 5), and a PCA
picture of the pairs' joint embeddings (Figure 9).

    python -m benchmarks.alignment_tables --checkpoint RUN [--data DIR] [--split val_unseen] [--seeds 0 1 2]
        [--picture pairs.png]

``RUN``: a run (or phase, or policy) directory of a policy with ``alignment: true``, e.g. after a
``contrastive`` phase. Accuracies are given per pair-sampling seed and as mean +- standard error.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from vlndist.agent import Agent
from vlndist.eval.alignment import next_step_similarity, pair_accuracy, pair_picture


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data")
    p.add_argument("--split", default="val_unseen")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--limit", type=int, default=0, help="first N instructions of the split (0: all)")
    p.add_argument("--picture", help="PNG of the pairs' joint embeddings (PCA)")
    args = p.parse_args(argv)
    t0 = time.time()
    agent = Agent.load(args.checkpoint, data=args.data)
    if agent.data_dir is None:
        raise SystemExit("no data directory: pass --data DIR")
    fo = agent.meta.get("feature_options")
    runs = [pair_accuracy(agent.policy, agent.vocab, agent.data_dir, args.split, fo, seed=s, limit=args.limit)
            for s in args.seeds]
    print(f"Table 4: alignment accuracy on {args.split} ({runs[0]['n_positive']} positive, "
          f"{runs[0]['n_negative']} negative pairs per seed; seeds {args.seeds})")
    print(f"{'pairs':<10}" + "".join(f"{'seed ' + str(s):>10}" for s in args.seeds) + f"{'mean':>10}{'SE':>8}")
    for key in ("positive", "negative", "all"):
        vals = np.array([r[key] for r in runs])
        se = vals.std(ddof=1) / np.sqrt(len(vals)) if len(vals) > 1 else float("nan")
        print(f"{key:<10}" + "".join(f"{v:>10.3f}" for v in vals) + f"{vals.mean():>10.3f}{se:>8.3f}")
    sim = next_step_similarity(agent.policy, agent.vocab, agent.data_dir, args.split, fo, limit=args.limit)
    print(f"\nTable 5: cosine similarity of the joint embedding with the next viewpoint ({sim['steps']} path steps)")
    print(f"correct move {sim['correct']:.3f}   wrong moves {sim['wrong']:.3f}   "
          f"correct higher at {100 * sim['correct_higher']:.1f}% of steps")
    if args.picture:
        pair_picture(args.picture, runs[0]["joint"], runs[0]["label"], f"{args.split}: joint embeddings (PCA)")
        print(f"\nFigure 9: {args.picture}")
    print(f"\nwall time {time.time() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
