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

import tempfile
import time
from pathlib import Path

import numpy as np

if __package__:
    from . import harness
else:  # python benchmarks/alignment_tables.py
    import harness

QUICK = {"seeds": [0], "limit": 20}


def quick_run(out: Path) -> Path:
    """A few contrastive updates of a tiny AST with an alignment model on the tiny world (the code path only)."""
    from learner.local import train

    cfg = harness.config("synthetic_ast_bc.yaml", [
        "envs=4", "batch_episodes=4", "feature_dim=32", "time_budget_s=0", "eval_splits=[val_seen]", "eval_every=2",
        "eval_limit=4", "phases=[{algo: contrastive, updates: 2}]",
        "model_config={tracker: ast, hidden: 16, word_dim: 16, angle_dim: 16, pose_dim: 8, attn_dim: 8, cand_dim: 8, "
        "head_hidden: 8, alignment: true, alignment_dim: 8}"], quick=True)
    train(cfg, out, quiet=True)
    return out


def main(argv=None) -> int:
    p = harness.parser(__doc__)
    p.add_argument("--checkpoint", help="run directory (required unless --quick)")
    p.add_argument("--data")
    p.add_argument("--split", default="val_unseen")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--limit", type=int, default=0, help="first N instructions of the split (0: all)")
    p.add_argument("--picture", help="PNG of the pairs' joint embeddings (PCA)")
    args = harness.parse(p, argv, quick=QUICK)
    from vlndist.agent import Agent
    from vlndist.eval.alignment import next_step_similarity, pair_accuracy, pair_picture

    t0 = time.time()
    with tempfile.TemporaryDirectory() as tmp:
        if args.checkpoint is None:
            if not args.quick:
                p.error("--checkpoint RUN is required (or --quick)")
            args.checkpoint, args.split = str(quick_run(Path(tmp) / "run")), "val_seen"
        agent = Agent.load(args.checkpoint, data=args.data)
        if agent.data_dir is None:
            p.error("no data directory: pass --data DIR")
        fo = agent.meta.get("feature_options")
        runs = [pair_accuracy(agent.policy, agent.vocab, agent.data_dir, args.split, fo, seed=s, limit=args.limit)
                for s in args.seeds]
        rows = []
        for key in ("positive", "negative", "all"):
            vals = np.array([r[key] for r in runs])
            se = vals.std(ddof=1) / np.sqrt(len(vals)) if len(vals) > 1 else float("nan")
            rows.append([key, *(f"{v:.3f}" for v in vals), f"{vals.mean():.3f}", f"{se:.3f}"])
        harness.print_table(["pairs", *(f"seed {s}" for s in args.seeds), "mean", "SE"], rows,
                            f"Table 4: alignment accuracy on {args.split} ({runs[0]['n_positive']} positive, "
                            f"{runs[0]['n_negative']} negative pairs per seed)")
        sim = next_step_similarity(agent.policy, agent.vocab, agent.data_dir, args.split, fo, limit=args.limit)
        harness.print_table(["next viewpoint", "cosine similarity"],
                            [["correct move", f"{sim['correct']:.3f}"], ["wrong moves (mean)", f"{sim['wrong']:.3f}"],
                             ["steps where correct > wrong", f"{sim['correct_higher']:.3f}"]],
                            f"Table 5: cosine similarity of the joint embedding ({sim['steps']} path steps)")
        if args.picture:
            pair_picture(args.picture, runs[0]["joint"], runs[0]["label"], f"{args.split}: joint embeddings (PCA)")
            print(f"\nFigure 9: {args.picture}")
    print(f"\nwall time {time.time() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
