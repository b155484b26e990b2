"""Analyses of one evaluation's episodes: success house by house, and where the episodes go wrong.

- :func:`per_house`: each house's (scan's) SR and the standard error of the split's mean over houses
  (SD / sqrt(houses)), what a split with few houses is short of: episodes of one house share its layout, so
  the binomial error of the pooled SR understates the spread between splits;
- :func:`failure_modes`: the move at which each episode first leaves the gold path, and in a synthetic world
  (``world.json``) whether a failure ends in the goal's room and whether the view of the gold first move
  shows an object of another room (the only cue of where an exit is that a view carries);
- :func:`sub_splits`: TL, SR and the repeated-error rate on the three sub-datasets of "11-777 Vision Language
  Navigation R2R" (external memory, contrastive alignment and DAgger), Table 3: repeated entities, long
  trajectories, long instructions;
- :func:`with_test_gold`: a scratch copy of a synthetic world whose test split has its gold paths back, so
  the test houses can be scored.

The functions return plain dicts (what ``vlndist eval --per-house / --failure-modes`` writes as JSON);
:func:`format_per_house` and :func:`format_failure_modes` make the printed tables.
"""

from __future__ import annotations

import collections
import json
import math
import os
from pathlib import Path

from .. import metrics
from ..data import DataDir

DEPARTURE_BUCKETS = ("1", "2", "3", "4", "5", "6+", "never")
# words naming places an instruction mentions, beside the object names of the data's own annotations
ROOM_WORDS = frozenset("""bathroom bedroom closet corridor den dining door doorway entrance entryway foyer garage
hall hallway kitchen landing laundry living lobby lounge office pantry patio porch room stair staircase step
terrace toilet balcony deck gym library""".split())
LONG_TRAJECTORY_STEPS = 6  # "trajectories longer than 6 steps"
LONG_INSTRUCTION_FRACTION = 0.2  # "the top 20% longest instructions"


# --- the test split's gold paths ------------------------------------------------------------------------
def with_test_gold(root: Path, scratch: Path) -> Path:
    """A data directory in ``scratch`` that is ``root`` (a synthetic world) with the test split's gold paths
    and distances restored from ``world.json``; ``root`` is not touched. Raises ValueError where ``root``
    keeps no test gold."""
    root = Path(root)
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
    out = Path(scratch) / "data"
    (out / "annotations").mkdir(parents=True)
    # links, not copies: a world's connectivity and objects are large, and only the test annotations change
    for entry in root.iterdir():
        if entry.name != "annotations":
            os.symlink(entry.resolve(), out / entry.name)
    for f in (root / "annotations").iterdir():
        if f.name != "R2R_test.json":
            os.symlink(f.resolve(), out / "annotations" / f.name)
    (out / "annotations" / "R2R_test.json").write_text(json.dumps(test))
    return out


def needs_test_gold(root: Path, split: str) -> bool:
    """Whether ``split`` is a test split without gold paths in a synthetic world that keeps them."""
    root = Path(root)
    return (split == "test" and (root / "world.json").is_file()
            and any(e.distance is None for e in DataDir(root).episodes("test")))


# --- per house --------------------------------------------------------------------------------------------
def per_house(data: DataDir, split: str, records: list[dict]) -> dict:
    """Per-episode records (``instr_id``, ``sr``) of a split, house by house: ``houses`` (one row per scan in
    the split's order: ``scan``, ``n`` instructions, ``sr``), the pooled ``sr``, the SD, min and max of a
    house's SR and ``se_of_mean`` (SD / sqrt(``n_houses``)); SD and SE are None with a single house."""
    if not records:
        raise ValueError(f"per-house SR of split {split!r}: no scored episodes")
    episodes = data.episodes(split)
    scan_of = {e.instr_id: e.scan for e in episodes}
    by = collections.defaultdict(list)
    for r in records:
        by[scan_of[r["instr_id"]]].append(float(r["sr"]))
    order = [s for s in dict.fromkeys(e.scan for e in episodes) if by[s]]
    rows = [{"scan": s, "n": len(by[s]), "sr": sum(by[s]) / len(by[s])} for s in order]
    srs = [r["sr"] for r in rows]
    mean = sum(srs) / len(srs)
    sd = math.sqrt(sum((x - mean) ** 2 for x in srs) / (len(srs) - 1)) if len(srs) > 1 else None
    return {"split": split, "n": len(records), "n_houses": len(rows),
            "sr": sum(sum(v) for v in by.values()) / len(records),
            "house_sd": sd, "house_min": min(srs), "house_max": max(srs),
            "se_of_mean": None if sd is None else sd / math.sqrt(len(rows)), "houses": rows}


# --- the sub-datasets of Table 3 ---------------------------------------------------------------------------
def noun_vocabulary(data: DataDir, scans) -> frozenset[str]:
    """The words that count as entities: every token of the object names annotated in ``scans`` (the
    ``objects/`` files; none when the directory has no annotations) and :data:`ROOM_WORDS`."""
    from ..data.features import object_vocabulary

    objects = data.root / "objects"
    words = set(ROOM_WORDS)
    if objects.is_dir():
        for token in object_vocabulary(objects, scans, dim=10**6):
            words.update(w for w in token.replace("#", " ").split() if w.isalpha() and len(w) > 2)
    return frozenset(words)


def _words(text: str) -> list[str]:
    return [w for w in "".join(c.lower() if c.isalpha() else " " for c in text).split()]


def repeated_entities(instruction: str, nouns: frozenset[str]) -> bool:
    """Whether a noun of ``nouns`` occurs at least twice in the instruction (a plural counts as its
    singular: ``doors`` is ``door``)."""
    seen = set()
    for w in _words(instruction):
        w = w if w in nouns else w[:-1] if w.endswith("s") and w[:-1] in nouns else None
        if w is None:
            continue
        if w in seen:
            return True
        seen.add(w)
    return False


def sub_splits(data: DataDir, split: str, records: list[dict]) -> dict:
    """TL, SR and the repeated-error rate of the scored ``records`` on the whole split and on its three
    sub-datasets (Table 3): ``repeated_entities`` (an entity noun occurring at least twice, see
    :func:`repeated_entities`), ``long_trajectories`` (gold paths of more than 6 steps) and
    ``long_instructions`` (the longest 20% of the split's instructions by word count, ties included).
    Membership depends on the episodes only, so two agents are compared on the same instructions."""
    if not records:
        raise ValueError(f"sub-splits of split {split!r}: no scored episodes")
    episodes = {e.instr_id: e for e in data.episodes(split)}
    eps = [episodes[r["instr_id"]] for r in records]
    nouns = noun_vocabulary(data, sorted({e.scan for e in episodes.values()}))
    lengths = sorted((len(_words(e.instruction)) for e in episodes.values()), reverse=True)
    cut = lengths[max(0, math.ceil(LONG_INSTRUCTION_FRACTION * len(lengths)) - 1)]
    members = {"all": [True] * len(eps),
               "repeated_entities": [repeated_entities(e.instruction, nouns) for e in eps],
               "long_trajectories": [len(e.path) - 1 > LONG_TRAJECTORY_STEPS for e in eps],
               "long_instructions": [len(_words(e.instruction)) >= cut for e in eps]}
    out = {"split": split, "n": len(records), "long_instruction_words": cut, "subsets": {}}
    for name, inside in members.items():
        rs = [r for r, m in zip(records, inside) if m]
        visited = sum(r.get("visited", 0) for r in rs)
        out["subsets"][name] = {
            "n": len(rs), "tl": sum(r["tl"] for r in rs) / len(rs) if rs else None,
            "sr": sum(r["sr"] for r in rs) / len(rs) if rs else None,
            "repeated_error_rate": sum(r.get("repeated_errors", 0) for r in rs) / visited if visited else None}
    return out


def format_sub_splits(result: dict) -> str:
    """The table of :func:`sub_splits`."""
    lines = [f"sub-datasets ({result['split']}; long instructions: >= {result['long_instruction_words']} words)", "",
             "| subset | instructions | TL | SR | repeated-error rate |", "|---|---|---|---|---|"]
    for name, r in result["subsets"].items():
        lines.append(f"| {name} | {r['n']} | {_num(r['tl'])} | {_num(r['sr'])} | {_num(r['repeated_error_rate'])} |")
    return "\n".join(lines)


def _num(x) -> str:
    return "n/a" if x is None else f"{x:.3f}"


def format_per_house(result: dict) -> str:
    """The per-house table of :func:`per_house` and its summary line."""
    lines = [f"per house ({result['split']}): {result['n']} instructions in {result['n_houses']} houses", "",
             "| house | instructions | SR |", "|---|---|---|"]
    lines += [f"| {r['scan']} | {r['n']} | {r['sr']:.3f} |" for r in result["houses"]]
    summary = (f"SR {result['sr']:.3f}; a house's SR: SD {_num(result['house_sd'])}, min {result['house_min']:.3f}, "
               f"max {result['house_max']:.3f}; standard error of the mean over {result['n_houses']} houses "
               f"{_num(result['se_of_mean'])}")
    return "\n".join([*lines, "", summary])


# --- failure modes ----------------------------------------------------------------------------------------
def first_departure(walk: list[str], gold: list[str]) -> int | None:
    """The 1-based move at which ``walk`` first leaves ``gold`` (consecutive repeats already removed; stopping
    short of the goal counts as leaving), or None when it follows all of ``gold``."""
    k = 0
    while k < min(len(walk), len(gold)) and walk[k] == gold[k]:
        k += 1
    return None if k >= len(gold) else k


def shows_another_room(root: Path, world: dict, scan, scan_name: str, start: str, step: str) -> bool:
    """Whether the view from ``start`` towards its neighbour ``step`` (the view index of that edge) shows an
    object of a room other than the start's, by the synthetic world's object files and ``world.json``."""
    i = scan.index[start]
    lo, hi = scan.nbr_ptr[i], scan.nbr_ptr[i + 1]
    k = [scan.viewpoint_ids[j] for j in scan.nbr_idx[lo:hi]].index(step)
    view = int(scan.nbr_view[lo + k])
    rooms = {o["id"]: o["room"] for o in world["scans"][scan_name]["objects"]}
    here = world["scans"][scan_name]["viewpoint_room"][start]
    objs = json.loads((Path(root) / "objects" / f"{scan_name}_{start}.json").read_text()).get(start, {})
    return any(view in o["visible_pos"] and rooms.get(int(oid), here) != here for oid, o in objs.items())


def _frac(num: int, den: int) -> float | None:
    return num / den if den else None


def failure_modes(data: DataDir, split: str, trajectories: dict[str, list[str]]) -> dict:
    """Where the walks of ``trajectories`` (instr_id -> viewpoint ids, episodes of ``split``) go wrong.

    ``n``, ``sr`` (the SR predicate, :func:`vlndist.metrics.is_success`); ``first_departure``: per bucket of
    :data:`DEPARTURE_BUCKETS` (the first move off the gold path; "never": the walk follows all of it, a
    failure then stops beyond the goal) the ``failures`` / ``successes`` counts and their fractions
    ``of_failures`` / ``of_successes``. In a synthetic world (``world.json`` in the data directory), also
    ``fail_goal_room`` / ``fail_other_room`` (fractions of all episodes) and ``first_move``: the first move's
    accuracy, overall and split by whether the gold first move's view shows another room; else those are None.
    """
    episodes = {e.instr_id: e for e in data.episodes(split)}
    world_file = data.root / "world.json"
    world = json.loads(world_file.read_text()) if world_file.is_file() else None
    wins = fail_goal_room = 0
    departure = collections.Counter()  # (success, bucket)
    cue = collections.Counter()  # (gold first move's view shows another room, first move right)
    for iid, vps in trajectories.items():
        ep = episodes.get(iid)
        if ep is None:
            raise ValueError(f"failure modes: {iid} is not an episode of {split} in {data.root}")
        if ep.distance is None:
            raise ValueError(f"failure modes: split {split!r} has no gold paths")
        scan = data.scan(ep.scan)
        walk = [scan.viewpoint_ids[i] for i in metrics.collapse(scan.index[v] for v in vps)]
        ok = metrics.is_success(float(scan.distances[scan.index[walk[-1]], scan.index[ep.path[-1]]]))
        wins += ok
        if world is not None and not ok:
            room = world["scans"][ep.scan]["viewpoint_room"]
            fail_goal_room += room[walk[-1]] == room[ep.path[-1]]
        d = first_departure(walk, list(ep.path))
        departure[(ok, "never" if d is None else DEPARTURE_BUCKETS[min(d, 6) - 1])] += 1
        if world is not None and len(ep.path) > 1:
            cue[(shows_another_room(data.root, world, scan, ep.scan, ep.path[0], ep.path[1]), d != 1)] += 1
    n = len(trajectories)
    if not n:
        raise ValueError(f"failure modes of split {split!r}: no episodes")
    fails = n - wins
    out = {"split": split, "n": n, "sr": wins / n, "failures": fails,
           "first_departure": {b: {"failures": departure[(False, b)], "successes": departure[(True, b)],
                                   "of_failures": _frac(departure[(False, b)], fails),
                                   "of_successes": _frac(departure[(True, b)], wins)} for b in DEPARTURE_BUCKETS},
           "fail_goal_room": None, "fail_other_room": None, "first_move": None}
    if world is not None:
        out["fail_goal_room"], out["fail_other_room"] = fail_goal_room / n, (fails - fail_goal_room) / n
        seen = {}
        for shows, name in ((True, "view_shows_another_room"), (False, "view_shows_no_other_room")):
            m = cue[(shows, True)] + cue[(shows, False)]
            seen[name] = {"episodes": m, "right": _frac(cue[(shows, True)], m)}
        total = sum(cue.values())
        out["first_move"] = {"episodes": total, "right": _frac(cue[(True, True)] + cue[(False, True)], total), **seen}
    return out


def format_failure_modes(result: dict) -> str:
    """The tables of :func:`failure_modes`."""
    lines = [f"failure modes ({result['split']}): {result['n']} episodes, SR {result['sr']:.3f}"]
    if result["fail_goal_room"] is not None:
        lines.append(f"failures ending in the goal's room: {result['fail_goal_room']:.3f} of all episodes; "
                     f"in another room: {result['fail_other_room']:.3f}")
    lines += ["", "| first move off the gold path | of the failures | of the successes |", "|---|---|---|"]
    for b in DEPARTURE_BUCKETS:
        row = result["first_departure"][b]
        label = "6 or later" if b == "6+" else b
        lines.append(f"| {label} | {_num(row['of_failures'])} | {_num(row['of_successes'])} |")
    move = result["first_move"]
    if move and move["episodes"]:
        lines += ["", f"first move right: {move['right']:.3f}"]
        for name, words in (("view_shows_another_room", "shows"), ("view_shows_no_other_room", "shows nothing of")):
            if move[name]["episodes"]:
                lines.append(f"  where the gold first move's view {words} another room ({move[name]['episodes']} "
                             f"episodes): right {move[name]['right']:.3f}")
    return "\n".join(lines)
