"""SR under k forced error-and-correction steps with the heading the walk back leaves (the protocol) and with
the start heading restored, for runs cached by ``benchmarks/ablations.py``.

    python benchmarks/forced_heading.py --results DIR [--variants t2_all t2_baseline t2_tree] [--seeds 5]

The tree paper's protocol (Fig. 1c) walks k steps off the gold path and back "reversely", so the agent
stands at the start facing away from the detour. A drop in SR then mixes two things: the detour in the
history, which is what the protocol means to test, and the turned-round heading, against which the
instruction's first turn ("turn left", said for the start heading) no longer reads. ``forced_heading=start``
(``vlndist.env.EnvConfig``) puts the start heading back after the return and changes nothing else, so the
two are told apart. Evaluation only, on the policies the ablation runs selected."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--results", required=True, help="the ablations' results directory")
    p.add_argument("--variants", nargs="+", default=["t2_all", "t2_tree", "t2_baseline"])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--ks", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    if args.ks[0] != 0 or min(args.ks) < 0:
        p.error("--ks must start with 0 (the drop is measured from it) and hold no negative k")
    import torch

    from learner.config import load_config
    from learner.local import resolve_data
    from vlndist.evaluate import PolicyEvaluator

    torch.set_num_threads(args.threads)
    results = Path(args.results)
    print("| variant | seed | heading after the return | " + " | ".join(f"k={k}" for k in args.ks)
          + f" | drop at k={args.ks[-1]} |\n|---" + "|---" * (len(args.ks) + 3) + "|")
    for v in args.variants:
        for s in range(args.seeds):
            run = results / v / f"seed-{s}-run"
            if not (results / v / f"seed-{s}.json").exists():
                continue
            ev = PolicyEvaluator(run / "policy", resolve_data(load_config(run / "config.yaml", [])))
            clean = ev.run("val_unseen", 0).summary["sr"]  # k = 0: no return, so no heading to choose
            for heading in ("reverse", "start"):
                sr = [clean if k == 0 else ev.run("val_unseen", 0, forced_errors=k, forced_heading=heading).summary["sr"]
                      for k in args.ks]
                print(f"| {v} | {s} | {heading} | " + " | ".join(f"{x:.3f}" for x in sr)
                      + f" | {sr[0] - sr[-1]:.3f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
