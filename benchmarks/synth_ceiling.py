"""The synthetic world's ceiling: the SR of a Bayes-optimal reader of its instructions.

    python -m benchmarks.synth_ceiling [--config configs/quickstart.yaml] [--split val_unseen ...] [--grid 9]
    python -m benchmarks.synth_ceiling --quick      (the tiny world's val_seen and val_unseen, a 2 x 2 grid)

What limits any agent here is what the instructions say: each one leaves out some turns, landmarks and room
changes at random (vlndist.data.synth.language). This script rebuilds the config's world exactly
(`generate.build_one_house`, the same random streams) and, for every instruction of the split, records what it
says (``route_instructions``, the generator's own function, checked against the instructions written to the
world's annotations, so a world made by another generator stops this script instead of skewing its numbers).
It then scores an agent that knows the generator:
it reads the instruction perfectly (turn classes, room types and object names; the synonyms that two names
share, such as "table", are resolved for it), perceives perfectly, and knows the route prior. For each
candidate goal of the start (every goal the route sampler could have drawn, with its sampling weight as the
prior) it computes the probability that the goal's shortest path would produce exactly these mentions (the
generator's own mention probabilities, marginalised over the instructor's talkativeness p_turn ~ U(0.4, 0.8)
and p_pass ~ U(0.25, 0.7) on a grid), and stops at the viewpoint with the most posterior mass within 3 m. Its
SR is an upper bound for a learned policy in the same world, up to the approximations named in
``mention_likelihood`` (both in the agent's favour or neutral).

Printed: the ceiling SR, how often the gold goal is the posterior's argmax, the mean posterior mass of the
gold success region, and the count of instructions whose own gold path was given zero likelihood (a check of
the model: it must be 0).
"""

from __future__ import annotations

import sys

import numpy as np

from vlndist.data import DataDir
from vlndist.data.synth.generate import build_one_house, passed_landmarks, route_instructions
from vlndist.data.synth.language import route_events
from vlndist.data.synth.routes import all_pairs, route_weights, sample_routes

if __package__:
    from . import harness
else:  # python benchmarks/synth_ceiling.py: this folder, not the repository root, is on sys.path
    import harness

SUCCESS_M = 3.0


class GeneratorMismatch(RuntimeError):
    """The world's annotations are not what this generator makes."""


def annotated(data: DataDir, split: str) -> dict:
    """(scan, start viewpoint, heading) -> the split's instructions of that episode, in order."""
    out: dict = {}
    for e in sorted(data.episodes(split), key=lambda e: (e.path_id, e.instr_id)):
        out.setdefault((e.scan, e.start, round(float(e.heading), 3)), []).append(e.instruction.strip())
    return out


def _sig(house, m: tuple) -> tuple:
    """A mention or event with landmarks as object names (what a perfect reader recovers)."""
    name = lambda i: None if i is None else house.objects[i].name  # noqa: E731
    kind = m[0]
    if kind == "turn":
        return ("turn", m[1], name(m[2]))
    if kind == "pass":
        return ("pass", name(m[1]))
    if kind == "stop":
        return ("stop", name(m[1]), m[2])
    return tuple(m)


def _outcomes(house, events: list[tuple], k: int, p_turn: float, p_pass: float) -> tuple[list, int]:
    """What event ``k`` can make the instruction say: ([(mentions, probability)], events consumed). A turn
    and the pass of its viewpoint's landmark are one unit (a turn said "at" the landmark uses it up)."""
    e = events[k]
    kind = e[0]
    if kind == "start":
        p = 0.85 * (0.6 if e[1] == "straight" else 1.0)
        return [((("start", e[1]),), p), ((), 1 - p)], 1
    if kind == "turn":
        t, lm = e[1], e[2]
        has_pass = k + 1 < len(events) and events[k + 1][0] == "pass"
        name = None if lm is None else house.objects[lm].name
        passes = [((("pass", name),), p_pass), ((), 1 - p_pass)] if has_pass else [((), 1.0)]
        out = []
        if t == "straight":
            for said, p in passes:
                out += [((("turn", t, None),) + said, 0.12 * p), (said, 0.88 * p)]
        else:
            with_lm = 0.4 if lm is not None else 0.0
            if with_lm:
                out.append(((("turn", t, name),), p_turn * with_lm))  # the landmark is used: no pass clause
            for said, p in passes:
                out += [((("turn", t, None),) + said, p_turn * (1 - with_lm) * p), (said, (1 - p_turn) * p)]
        return out, 2 if has_pass else 1
    if kind == "leave":
        nxt = events[k + 1][0] if k + 1 < len(events) else ""
        p = 0.55 if nxt in ("enter", "stairs") else 0.85
        return [((e,), p), ((), 1 - p)], 1
    if kind == "enter":
        last = k + 2 >= len(events)
        p = 0.15 + 0.85 * 0.85 if e[1] != "hallway" and not last else 0.85
        return [((e,), p), ((), 1 - p)], 1
    if kind == "stairs":
        return [((e,), 1.0)], 1
    if kind == "stop":
        _, lm, rtype, entered = e
        if lm is None:
            return [((("stop", None, rtype),), 1.0)], 1
        name = house.objects[lm].name
        p = 0.3 if entered else 0.15
        return [((("stop", name, rtype),), p), ((("stop", name, None),), 1 - p)], 1
    raise ValueError(f"event {e!r}: not one route_events makes here (a pass always follows its turn)")


def mention_likelihood(house, events: list[tuple], said: list[tuple], p_turn: float, p_pass: float) -> float:
    """P(the instruction says exactly ``said`` | the path's ``events``), by dynamic programming over the
    events in order. Approximations: the 10-40 word rejection and the de-duplication of a path's three
    instructions are ignored, and a landmark already named at an earlier viewpoint can be named again."""
    said = [tuple(s) for s in said]
    n = len(said)
    f = np.zeros(n + 1)
    f[0] = 1.0
    k = 0
    while k < len(events):
        outs, used = _outcomes(house, events, k, p_turn, p_pass)
        g = np.zeros(n + 1)
        for j in np.nonzero(f)[0]:
            for m, p in outs:
                if p > 0 and tuple(said[j:j + len(m)]) == m:
                    g[j + len(m)] += f[j] * p
        f = g
        k += used
    return float(f[n])


def ceiling(config, split: str, grid: list, data: DataDir) -> dict:
    """The Bayes-optimal reader on every instruction of ``split`` of the config's world."""
    cfg, seed = config.synth_config, config.synthetic_seed
    first = {"val_seen": 0, "val_unseen": cfg.train_houses, "test": cfg.train_houses + cfg.val_unseen_houses}
    count = {"val_seen": cfg.train_houses, "val_unseen": cfg.val_unseen_houses, "test": cfg.test_houses}
    written = annotated(data, split)
    n = wins = argmax_gold = zero = 0
    gold_mass = []
    for index in range(first[split], first[split] + count[split]):
        b = build_one_house(cfg, seed, index)
        house = b.house
        n_routes = (cfg.train_paths_per_house + cfg.val_seen_paths_per_house if split == "val_seen"
                    else cfg.unseen_paths_per_house)
        routes = sample_routes(b.r_routes, house, b.candidates, n_routes)
        if split == "val_seen":
            # a train house's language stream makes its train episodes first: replay them
            for r in routes[:cfg.train_paths_per_house]:
                route_instructions(b.r_language, house, r, b.shown, cfg)
            routes = routes[cfg.train_paths_per_house:]
        dist, _ = all_pairs(house)
        by_start: dict[int, list] = {}
        for r, w in zip(b.candidates, route_weights(house, b.candidates)):
            by_start.setdefault(r.ends[0], []).append((r, w))
        for route in routes:
            heading, texts, mentions = route_instructions(b.r_language, house, route, b.shown, cfg)
            key = (house.scan, b.ids[route.ends[0]], heading)
            if written.get(key) != [t.strip() for t in texts]:
                raise GeneratorMismatch(f"{house.scan}: the generator does not make the world's instructions for the "
                                        f"episode at {key}: was the world written by another version?")
            cands = by_start[route.ends[0]]
            goals = np.array([r.ends[1] for r, _ in cands])
            prior = np.array([w for _, w in cands])
            events = [route_events(house, r.path, heading, passed_landmarks(house, r, b.shown), r.stop_object)
                      for r, _ in cands]
            gold = route.ends[1]
            for said in mentions:
                said = [_sig(house, m) for m in said]
                like = np.array([np.mean([mention_likelihood(house, ev, said, pt, pp) for pt, pp in grid])
                                 for ev in events])
                g_i = int(np.nonzero(goals == gold)[0][0])
                zero += like[g_i] == 0
                post = prior * like
                post = post / post.sum() if post.sum() > 0 else prior / prior.sum()
                near = dist[np.ix_(goals, goals)] <= SUCCESS_M  # near[i, j]: goal j within 3 m of goal i
                mass = near @ post
                choice = goals[int(np.argmax(mass))]
                wins += dist[choice, gold] <= SUCCESS_M
                argmax_gold += goals[int(np.argmax(post))] == gold
                gold_mass.append(float(post[dist[gold, goals] <= SUCCESS_M].sum()))
                n += 1
    return {"n": n, "sr": wins / n, "argmax": argmax_gold / n, "mass": float(np.mean(gold_mass)), "zero": int(zero)}


def main(argv: list[str] | None = None) -> int:
    ap = harness.parser(__doc__)
    ap.add_argument("--config", default=str(harness.CONFIGS / "quickstart.yaml"))
    ap.add_argument("--split", nargs="+", default=["val_unseen"], choices=["val_unseen", "test", "val_seen"])
    ap.add_argument("--grid", type=int, default=9, help="grid points per talkativeness parameter")
    args = harness.parse(ap, argv, quick={"config": "smoke.yaml", "split": ["val_seen", "val_unseen"], "grid": 2})
    config = harness.config(args.config, quick=args.quick)
    if config.data != "synthetic":
        raise SystemExit(f"{args.config}: data is {config.data!r}, not the synthetic world")
    data = DataDir(harness.data_dir(config))  # the world as written: what the replayed instructions must match
    q = (np.arange(args.grid) + 0.5) / args.grid
    grid = [(0.4 + 0.4 * a, 0.25 + 0.45 * b) for a in q for b in q]
    for split in args.split:
        r = ceiling(config, split, grid, data)
        print(f"world: {args.config} (synthetic seed {config.synthetic_seed}), split {split}: {r['n']} instructions")
        harness.print_table(["agent", "quantity", "value"], [
            ["Bayes-optimal reader", "SR (stop at the most probable 3 m region)", f"{r['sr']:.3f}"],
            ["", "gold goal is the posterior's argmax", f"{r['argmax']:.3f}"],
            ["", "mean posterior mass within 3 m of the gold goal", f"{r['mass']:.3f}"],
            ["", "gold paths given zero likelihood (model check, must be 0)", r["zero"]]])
    return 0


if __name__ == "__main__":
    sys.exit(main())
