"""External memory, contrastive pre-training and DAgger, side by side with the same navigator without them.

    python -m benchmarks.memory_dagger_ablation [--config synthetic_ast_dagger.yaml] [--bc-updates N]
        [--dagger-updates N] [--contrastive-updates N] [--seeds 0 1 2] [--split val_unseen] [--threads 1]
        [--variants bc bc-memory bc-contrastive dagger memory contrastive] [--out DIR] [--set key=value ...]
        [--quick]

The three methods of "11-777 Vision Language Navigation R2R" (external memory, contrastive alignment and
DAgger), each measured against the policy it adds to, every variant trained for the same navigation updates
(stopped by update counts; no time budget) on the config's world and evaluated greedily on every instruction
of ``--split``:

- ``bc``: ``--bc-updates + --dagger-updates`` of teacher forcing (BC) only;
- ``dagger``: ``--bc-updates`` of BC, then ``--dagger-updates`` of student forcing labelled by the DAgger
  oracle (the get-back path's next viewpoint when off the gold path; section 3.3);
- ``memory``: ``dagger`` with the external memory (``model_config.memory: true``; section 3.1);
- ``contrastive``: ``--contrastive-updates`` of alignment pre-training, then ``dagger`` reading the joint
  representation (``model_config.alignment: true``; section 3.2);
- ``bc-memory``, ``bc-contrastive``: the same two additions to ``bc``.

Printed per variant, mean +- standard error over the seeds: SR, SPL, TL, the repeated-error rate (Table 2),
TL on the long-trajectory and repeated-entity sub-datasets (Table 3), the get-back rate (Table 7), the
back-to-previous-state rate (Table 8), and the wall time of its runs.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np

if __package__:
    from . import harness
else:  # python benchmarks/memory_dagger_ablation.py
    import harness

QUICK = {"bc_updates": 2, "dagger_updates": 2, "contrastive_updates": 2, "seeds": [0], "eval_limit": 8}
QUICK_SET = ["envs=4", "batch_episodes=4", "feature_dim=32",
             ("model_config={tracker: ast, hidden: 16, word_dim: 16, angle_dim: 16, pose_dim: 8, attn_dim: 8, "
              "cand_dim: 8, head_hidden: 8}")]
COLUMNS = ("sr", "spl", "tl", "repeated_error_rate", "tl_long_trajectories", "tl_repeated_entities",
           "get_back_rate", "back_to_previous_rate")


def variant_keys(name: str, model_config: dict, bc: int, dagger: int, contrastive: int) -> list[str]:
    """The config overrides of one variant (its phases and model options)."""
    bc_phase = f"{{algo: bc, updates: {bc}}}"
    dagger_phase = f"{{algo: dagger, updates: {dagger}, beta0: 0.0, beta_min: 0.0}}"
    mc = dict(model_config)
    first, _, extra = name.partition("-")
    if first not in ("bc", "dagger", "memory", "contrastive") or extra not in ("", "memory", "contrastive") \
            or (extra and first != "bc"):
        raise ValueError(f"unknown variant {name!r} (bc, bc-memory, bc-contrastive, dagger, memory, contrastive)")
    method = extra or (first if first in ("memory", "contrastive") else "")
    phases = [f"{{algo: bc, updates: {bc + dagger}}}"] if first == "bc" else [bc_phase, dagger_phase]
    if method == "memory":
        mc["memory"] = True
    elif method == "contrastive":
        phases = [f"{{algo: contrastive, updates: {contrastive}}}"] + phases
        mc["alignment"] = True
    inline = ", ".join(f"{k}: {json.dumps(v)}" for k, v in mc.items())
    return [f"phases=[{', '.join(phases)}]", f"model_config={{{inline}}}"]


def evaluate(run: Path, split: str, limit: int, seed: int) -> dict:
    """The final policy of ``run`` (its last phase's) on ``split``: the summary metrics and the sub-dataset TLs."""
    from vlndist.eval import analysis
    from vlndist.eval.policy import PolicyEvaluator
    from vlndist.eval.scoring import score_results
    from vlndist.serve.loading import resolve_policy

    src = resolve_policy(str(run))
    last = sorted((run / "phases").iterdir())[-1] / "policy"
    ev = PolicyEvaluator(last, src.data_dir, seed=seed)
    result = ev.run(split, limit)
    _, records = score_results(ev.data, split, result.trajectories, "results", allow_missing=bool(limit))
    sub = analysis.sub_splits(ev.data, split, records)["subsets"]
    out = {k: result.summary.get(k) for k in COLUMNS if not k.startswith("tl_")}
    out["tl_long_trajectories"] = sub["long_trajectories"]["tl"]
    out["tl_repeated_entities"] = sub["repeated_entities"]["tl"]
    return out


def mean_se(values) -> str:
    v = np.array([x for x in values if x is not None], dtype=float)
    if not len(v):
        return "n/a"
    se = v.std(ddof=1) / np.sqrt(len(v)) if len(v) > 1 else float("nan")
    return f"{v.mean():.3f} +- {se:.3f}" if len(v) > 1 else f"{v.mean():.3f}"


def main(argv=None) -> None:
    p = harness.parser(__doc__)
    p.add_argument("--config", default="synthetic_ast_dagger.yaml")
    p.add_argument("--bc-updates", type=int, default=300)
    p.add_argument("--dagger-updates", type=int, default=300)
    p.add_argument("--contrastive-updates", type=int, default=300)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--variants", nargs="+", default=["bc", "dagger", "memory", "contrastive"])
    p.add_argument("--split", default="val_unseen")
    p.add_argument("--eval-limit", type=int, default=0, help="instructions of --split evaluated (0: all)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=None, help="run directories (default: a temporary directory)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    args = harness.parse(p, argv, quick=QUICK)
    from learner.local import train

    base = harness.config(args.config, (QUICK_SET if args.quick else []) + args.overrides, quick=args.quick)
    rows, seconds = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp)
        for name in args.variants:
            for seed in args.seeds:
                keys = variant_keys(name, base.model_config, args.bc_updates, args.dagger_updates,
                                    args.contrastive_updates)
                common = ["time_budget_s=0", f"eval_every={10 ** 6}", f"checkpoint_every={10 ** 6}", "eval_limit=64",
                          f"eval_splits=[{args.split}]", f"torch_threads={args.threads}", f"seed={seed}"]
                cfg = harness.config(args.config, (QUICK_SET if args.quick else []) + args.overrides + common + keys,
                                     quick=args.quick)
                run = out / f"{name}-seed{seed}"
                with harness.Stopwatch() as sw:
                    if not (run / "phases").is_dir():
                        train(cfg, run, quiet=True)
                m = evaluate(run, args.split, args.eval_limit, seed)
                rows.setdefault(name, []).append(m)
                seconds[name] = seconds.get(name, 0.0) + sw.seconds
                print(f"{name} seed {seed}: " + ", ".join(f"{k} {v:.3f}" for k, v in m.items() if v is not None)
                      + f" ({sw.seconds:.0f} s)", flush=True)
    table = [[name] + [mean_se([m[k] for m in ms]) for k in COLUMNS] + [f"{seconds[name]:.0f}"]
             for name, ms in rows.items()]
    harness.print_table(["variant", *COLUMNS, "wall s"], table,
                        f"{args.config}: {args.bc_updates} BC + {args.dagger_updates} DAgger updates "
                        f"(contrastive: {args.contrastive_updates} first), seeds {args.seeds}, {args.split}, "
                        f"{args.threads} thread(s), load {harness.loadavg()}")


if __name__ == "__main__":
    main()
