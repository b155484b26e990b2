"""Where a trained policy's episodes go wrong: the move at which each one first leaves the gold path.

    python benchmarks/failure_modes.py RUN [--split val_unseen] [--data DIR]

Reads ``RUN/eval/<split>/results.json`` (the standard results format every run writes) and the data
directory the run trained on (``data:`` of ``RUN/config.yaml``, or ``--data``). For every episode: success
(the final viewpoint within 3 m of the goal along the graph, the SR criterion); the first move that is not
the gold path's next viewpoint (1 = the first move; "never" = the walk follows the whole gold path, and a
failure then is a stop beyond the goal); and, in a synthetic world (``world.json``), whether the episode
ends in the goal's room, and whether the view of the gold first move from the start shows an object of
another room (the only cue of where an exit is that a view carries), with the first move's accuracy in each
case. Prints the fractions.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vlndist.data import DataDir  # noqa: E402

SUCCESS_M = 3.0


def first_departure(walk: list[str], gold: list[str]) -> int | None:
    """The 1-based move at which ``walk`` first leaves ``gold`` (consecutive repeats already removed), or
    None when it follows all of ``gold``."""
    k = 0
    while k < min(len(walk), len(gold)) and walk[k] == gold[k]:
        k += 1
    return None if k >= len(gold) else k


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--split", default="val_unseen")
    ap.add_argument("--data", type=Path, default=None, help="data directory (default: the run's own)")
    args = ap.parse_args()
    results_path = args.run / "eval" / args.split / "results.json"
    if not results_path.is_file():
        print(f"failure_modes: {results_path} does not exist (train or eval the run on {args.split} first)",
              file=sys.stderr)
        return 2
    root = args.data or Path(yaml.safe_load((args.run / "config.yaml").read_text())["data"])
    data = DataDir(root)
    episodes = {e.instr_id: e for e in data.episodes(args.split)}
    world = json.loads((root / "world.json").read_text()) if (root / "world.json").is_file() else None
    counts = collections.Counter()
    departure = collections.Counter()
    cue = collections.Counter()  # (gold first move's view shows another room, first move right)
    n = 0
    for rec in json.loads(results_path.read_text()):
        ep = episodes.get(rec["instr_id"])
        if ep is None:
            print(f"failure_modes: {rec['instr_id']} of {results_path} is not an episode of {args.split} in {root}",
                  file=sys.stderr)
            return 2
        scan = data.scan(ep.scan)
        traj = [t[0] for t in rec["trajectory"]]
        walk = traj[:1] + [v for a, v in zip(traj, traj[1:]) if v != a]
        ok = scan.distances[scan.index[walk[-1]], scan.index[ep.path[-1]]] <= SUCCESS_M
        n += 1
        counts["success"] += ok
        if world is not None:
            room = world["scans"][ep.scan]["viewpoint_room"]
            counts["fail_goal_room" if room[walk[-1]] == room[ep.path[-1]] else "fail_other_room"] += not ok
        d = first_departure(walk, list(ep.path))
        departure[(bool(ok), "never" if d is None else min(d, 6))] += 1
        if world is not None and len(ep.path) > 1:
            cue[(shows_another_room(root, world, scan, ep.scan, ep.path[0], ep.path[1]), d != 1)] += 1
    fails = n - counts["success"]
    print(f"{args.run} on {args.split}: {n} episodes, SR {counts['success'] / n:.3f}")
    if world is not None:
        print(f"failures ending in the goal's room: {counts['fail_goal_room'] / n:.3f} of all episodes; "
              f"in another room: {counts['fail_other_room'] / n:.3f}")
    print("\n| first move off the gold path | of the failures | of the successes |\n|---|---|---|")
    wins = counts["success"]
    for d in (1, 2, 3, 4, 5, 6, "never"):
        label = "6 or later" if d == 6 else str(d)
        print(f"| {label} | {departure[(False, d)] / max(1, fails):.3f} | {departure[(True, d)] / max(1, wins):.3f} |")
    if cue:
        print(f"\nfirst move right: {(cue[(True, True)] + cue[(False, True)]) / sum(cue.values()):.3f}")
    for seen in (True, False):
        m = cue[(seen, True)] + cue[(seen, False)]
        if m:
            print(f"  where the gold first move's view {'shows' if seen else 'shows nothing of'} another room "
                  f"({m} episodes): right {cue[(seen, True)] / m:.3f}")
    return 0


def shows_another_room(root: Path, world: dict, scan, scan_name: str, start: str, step: str) -> bool:
    """Whether the view from ``start`` towards its neighbour ``step`` (the view index of that edge) shows an
    object of a room other than the start's, by the synthetic world's object files and ``world.json``."""
    i = scan.index[start]
    lo, hi = scan.nbr_ptr[i], scan.nbr_ptr[i + 1]
    k = [scan.viewpoint_ids[j] for j in scan.nbr_idx[lo:hi]].index(step)
    view = int(scan.nbr_view[lo + k])
    rooms = {o["id"]: o["room"] for o in world["scans"][scan_name]["objects"]}
    here = world["scans"][scan_name]["viewpoint_room"][start]
    objs = json.loads((root / "objects" / f"{scan_name}_{start}.json").read_text()).get(start, {})
    return any(view in o["visible_pos"] and rooms.get(int(oid), here) != here for oid, o in objs.items())


if __name__ == "__main__":
    raise SystemExit(main())
