"""Generate the default synthetic world, time it, and compare its statistics with the real R2R sample.

    python benchmarks/synth_stats.py [--seed S] [--scans N]

Prints a markdown table (synthetic vs real) and the floors: the SR of the reference agents of
``vlndist.baselines`` (random walk, rule-based follower; the shortest-path agent as the ceiling) on the
synthetic val_unseen and test, and on the real val_seen. The real sample is read from ``VLNDIST_R2R_DIR``
(default ``../shared/data/r2r`` beside the repository) and skipped with a message when absent. Nothing is
written outside a temporary directory (and the feature cache).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vlndist.data.synth import SynthConfig, generate_world, world_statistics  # noqa: E402
from vlndist import metrics  # noqa: E402
from vlndist.baselines import make_agent, run_agent  # noqa: E402
from vlndist.data import DataDir  # noqa: E402
from vlndist.data.paths import r2r_dir  # noqa: E402
from vlndist.data.synth.stats import markdown_table  # noqa: E402
from vlndist.evaluation import episode_record  # noqa: E402


def floors(root: Path, splits) -> dict:
    """SR of the random and rule-based agents (the floors) on each split."""
    data = DataDir(root)
    out = {}
    for split in splits:
        episodes = {e.instr_id: e for e in data.episodes(split)}
        for agent in ("random", "rules"):
            walks = run_agent(data, split, make_agent(agent, data), seed=0)
            summary = metrics.pool([episode_record(data, episodes[i], w) for i, w in walks.items()])
            out[f"{agent}_sr_{split}"] = round(summary["sr"], 3)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scans", type=int, default=None, help="number of houses (default: SynthConfig's 24)")
    args = ap.parse_args()
    cfg = SynthConfig() if args.scans is None else SynthConfig.with_scans(args.scans)

    columns = {}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "synth"
        t0 = time.perf_counter()
        stats = generate_world(out, cfg, seed=args.seed)
        total = time.perf_counter() - t0
        gen = stats.pop("generation_s")
        columns[f"synthetic (seed {args.seed})"] = {**stats, **floors(out, ("val_unseen",))}

    real = r2r_dir()
    if real is not None and (real / "connectivity").is_dir():
        t1 = time.perf_counter()
        rstats = world_statistics(real)
        rstats.update(floors(real, ("val_seen",)))
        columns["real R2R sample"] = rstats
        real_s = time.perf_counter() - t1
    else:
        print(f"(real R2R sample not found at {real}: set VLNDIST_R2R_DIR to compare)\n")
        real_s = None

    print(f"generation: {gen:.2f} s for {cfg.houses} houses (generate + write); {total:.2f} s with the "
          f"statistics pass" + (f"; real-sample statistics {real_s:.2f} s" if real_s is not None else ""))
    print()
    print(markdown_table(columns))


if __name__ == "__main__":
    main()
