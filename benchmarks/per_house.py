"""A trained policy's SR house by house, and how precisely a split of that many houses measures it.

    python benchmarks/per_house.py RUN [--split val_unseen] [--data DIR]

Scores the run's saved policy (``RUN/policy``) greedily on every instruction of the split (the protocol the
policy was trained with) and prints, per house (scan), the number of instructions and the SR, then the
split's pooled SR, the standard deviation of a house's SR and the standard error of the mean over houses
(SD / sqrt(houses)). That last figure is what a split with few houses is short of: episodes of one house
share its layout, so the binomial error of the pooled SR understates the spread between splits.

``--split test`` on a synthetic world scores the test houses too: their gold paths are not in the R2R-format
test annotations (the real test format has only the start), but ``world.json`` keeps them, and they are
restored into a scratch data directory (links to the world's files, new annotations) for this run only.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import sys
import tempfile
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vlndist.data import DataDir  # noqa: E402
from vlndist.evaluate import PolicyEvaluator  # noqa: E402
from vlndist.evaluation import score_results  # noqa: E402


def with_test_gold(root: Path, scratch: Path) -> Path:
    """A data directory in ``scratch`` that is ``root`` (a synthetic world) with the test split's gold paths
    and distances restored from ``world.json``. Raises ValueError where ``root`` keeps no test gold."""
    world_file = root / "world.json"
    if not world_file.is_file():
        raise ValueError(f"{root} is not a synthetic world (no world.json): its test split has no gold paths")
    meta = json.loads(world_file.read_text())["episodes"]
    test = json.loads((root / "annotations" / "R2R_test.json").read_text())
    for ep in test:
        gold = meta.get(str(ep["path_id"]), {})
        if "path" not in gold or "distance" not in gold:
            raise ValueError(f"{world_file}: no gold path for test path_id {ep['path_id']}")
        ep["path"], ep["distance"] = gold["path"], gold["distance"]
    out = scratch / "data"
    (out / "annotations").mkdir(parents=True)
    for entry in root.iterdir():
        if entry.name != "annotations":
            os.symlink(entry.resolve(), out / entry.name)
    for f in (root / "annotations").iterdir():
        if f.name != "R2R_test.json":
            os.symlink(f.resolve(), out / "annotations" / f.name)
    (out / "annotations" / "R2R_test.json").write_text(json.dumps(test))
    return out


def house_table(data: DataDir, split: str, records: list[dict]) -> tuple[list[tuple[str, int, float]], dict]:
    """Per house (scan, in the split's order): (scan, instructions, SR); and the pooled SR, the SD of a
    house's SR and the standard error of their mean."""
    scan_of = {e.instr_id: e.scan for e in data.episodes(split)}
    by = collections.defaultdict(list)
    for r in records:
        by[scan_of[r["instr_id"]]].append(r["sr"])
    order = list(dict.fromkeys(e.scan for e in data.episodes(split)))
    rows = [(s, len(by[s]), sum(by[s]) / len(by[s])) for s in order if by[s]]
    srs = [sr for _, _, sr in rows]
    mean = sum(srs) / len(srs)
    sd = math.sqrt(sum((x - mean) ** 2 for x in srs) / (len(srs) - 1)) if len(srs) > 1 else 0.0
    pooled = sum(sum(v) for v in by.values()) / sum(len(v) for v in by.values())
    return rows, {"sr": pooled, "house_sd": sd, "se_of_mean": sd / math.sqrt(len(srs)), "houses": len(srs)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--split", default="val_unseen")
    ap.add_argument("--data", type=Path, default=None, help="data directory (default: the run's own)")
    args = ap.parse_args()
    policy_dir = args.run / "policy"
    if not policy_dir.is_dir():
        print(f"per_house: {policy_dir} does not exist (a run directory of `vlndist train`?)", file=sys.stderr)
        return 2
    root = args.data or Path(yaml.safe_load((args.run / "config.yaml").read_text())["data"])
    with tempfile.TemporaryDirectory() as scratch:
        try:
            data_root = with_test_gold(root, Path(scratch)) if args.split == "test" else root
        except ValueError as e:
            print(f"per_house: {e}", file=sys.stderr)
            return 2
        result = PolicyEvaluator(policy_dir, data_root).run(args.split)
        data = DataDir(data_root)
        _, records = score_results(data, args.split, result.trajectories)
        rows, summary = house_table(data, args.split, records)
    print(f"{args.run} on {args.split}: {len(records)} instructions in {summary['houses']} houses\n")
    print("| house | instructions | SR |\n|---|---|---|")
    for scan, n, sr in rows:
        print(f"| {scan} | {n} | {sr:.3f} |")
    print(f"\nSR {summary['sr']:.3f}; a house's SR: SD {summary['house_sd']:.3f}, min {min(r[2] for r in rows):.3f}, "
          f"max {max(r[2] for r in rows):.3f}; standard error of the mean over {summary['houses']} houses "
          f"{summary['se_of_mean']:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
