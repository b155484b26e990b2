"""SR under k forced error-and-correction steps with the heading the walk back leaves (the protocol) and with
the start heading restored, for runs cached by ``benchmarks/ablations.py``.

    python -m benchmarks.forced_heading --results DIR [--variants t2_all t2_baseline t2_tree] [--seeds 5]
                                        [--ks 0 1 2] [--limit N]
    python -m benchmarks.forced_heading --quick      (a few updates of a tiny run in a temporary directory)

The protocol of Fig. 1c in Zhou and Mu 2023, "Tree-Structured Trajectory Encoding for Vision-and-Language
Navigation", walks k steps off the gold path and back "reversely", so the agent stands at the start facing
away from the detour. A drop in SR then mixes two things: the detour in the history, which is what the
protocol means to test, and the turned-round heading, against which the instruction's first turn ("turn
left", said for the start heading) no longer reads. ``forced_heading=start`` (``vlndist.env.EnvConfig``) puts
the start heading back after the return and changes nothing else, so the two are told apart. Evaluation only,
on the policies the ablation runs selected."""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

if __package__:
    from . import harness
else:  # python benchmarks/forced_heading.py: this folder, not the repository root, is on sys.path
    import harness


def quick_results(root: Path) -> Path:
    """An ablation results directory holding one tiny trained run, as ``t2_all`` seed 0."""
    harness.train_quick(root / "t2_all" / "seed-0-run")
    (root / "t2_all" / "seed-0.json").write_text("{}")
    return root


def main(argv: list[str] | None = None) -> int:
    p = harness.parser(__doc__)
    p.add_argument("--results", help="the ablations' results directory (--quick: a tiny run of its own)")
    p.add_argument("--variants", nargs="+", default=["t2_all", "t2_tree", "t2_baseline"])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--ks", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--limit", type=int, default=0, help="the first N val_unseen instructions only (0: all)")
    p.add_argument("--threads", type=int, default=1)
    args = harness.parse(p, argv, quick={"seeds": 1, "ks": [0, 1], "limit": 8})
    if args.ks[0] != 0 or min(args.ks) < 0:
        p.error("--ks must start with 0 (the drop is measured from it) and hold no negative k")
    if not args.results and not args.quick:
        p.error("--results is required (or --quick)")
    import torch

    from vlndist.eval.policy import PolicyEvaluator

    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory(prefix="vlndist-forced-heading-") as tmp:
        results = Path(args.results) if args.results else quick_results(Path(tmp))
        rows = []
        for v in args.variants:
            for s in range(args.seeds):
                run = results / v / f"seed-{s}-run"
                if not (results / v / f"seed-{s}.json").exists():
                    continue
                # the run's config.yaml names its resolved data directory
                ev = PolicyEvaluator(run / "policy", harness.data_dir(harness.config(run / "config.yaml")))
                clean = ev.run("val_unseen", args.limit).summary["sr"]  # k = 0: no return, no heading to choose
                for heading in ("reverse", "start"):
                    sr = [clean if k == 0 else
                          ev.run("val_unseen", args.limit, forced_errors=k, forced_heading=heading).summary["sr"]
                          for k in args.ks]
                    rows.append([v, s, heading, *(f"{x:.3f}" for x in sr), f"{sr[0] - sr[-1]:.3f}"])
                    print(f"  {v} seed {s}, heading {heading}: done", file=sys.stderr, flush=True)
    harness.print_table(["variant", "seed", "heading after the return", *(f"k={k}" for k in args.ks),
                         f"drop at k={args.ks[-1]}"], rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
