"""vlndist.eval.analysis against hand values: the per-house table and its standard error, the first departure
from the gold path, the failure modes on the tiny world (with and without a hand-written world.json), the
other-room cue of a view, and the test gold restored from a synthetic world's world.json."""

from __future__ import annotations

import collections
import json

import pytest

from vlndist.data import DataDir
from vlndist.eval import analysis

Ep = collections.namedtuple("Ep", "instr_id scan")


class TwoHouses:  # the episodes() of a DataDir: four instructions in h1, two in h2
    def episodes(self, split):
        return [Ep(f"{i}_0", "h1" if i < 4 else "h2") for i in range(6)]


def test_per_house_against_hand_values():
    records = [{"instr_id": f"{i}_0", "sr": float(s)} for i, s in enumerate([1, 1, 0, 1, 1, 0])]
    r = analysis.per_house(TwoHouses(), "val_unseen", records)  # h1: 3 of 4, h2: 1 of 2
    assert r["houses"] == [{"scan": "h1", "n": 4, "sr": 0.75}, {"scan": "h2", "n": 2, "sr": 0.5}]
    assert (r["n"], r["n_houses"], r["house_min"], r["house_max"]) == (6, 2, 0.5, 0.75)
    assert r["sr"] == pytest.approx(4 / 6)  # pooled over episodes, not the mean of the houses (0.625)
    assert r["house_sd"] == pytest.approx(0.25 / 2 ** 0.5)  # sd of (0.75, 0.5), n - 1 in the denominator
    assert r["se_of_mean"] == pytest.approx(0.125)
    text = analysis.format_per_house(r)
    assert "| h1 | 4 | 0.750 |" in text and "| h2 | 2 | 0.500 |" in text
    assert "6 instructions in 2 houses" in text and "over 2 houses 0.125" in text
    # a subset (as --limit scores) that reaches one house: no spread to measure, said so rather than 0
    one = analysis.per_house(TwoHouses(), "val_unseen", records[:3])
    assert one["n_houses"] == 1 and one["house_sd"] is None and one["se_of_mean"] is None
    assert one["sr"] == pytest.approx(2 / 3) and "SD n/a" in analysis.format_per_house(one)
    with pytest.raises(ValueError, match="no scored episodes"):
        analysis.per_house(TwoHouses(), "val_unseen", [])


def test_first_departure():
    gold = ["a", "b", "c"]
    assert analysis.first_departure(["a", "b", "c"], gold) is None
    assert analysis.first_departure(["a", "b", "c", "b"], gold) is None  # all of gold, then beyond the goal
    assert analysis.first_departure(["a", "d"], gold) == 1
    assert analysis.first_departure(["a", "b", "d", "c"], gold) == 2
    assert analysis.first_departure(["a", "b"], gold) == 2  # a stop short of the goal leaves it too


def _tiny_world_json(root, objects_room: int, visible: list[int]) -> None:
    """A world.json for the tiny world: a and b in room 0, c and d in room 1; from a, one object of room
    ``objects_room`` seen in the views ``visible``."""
    world = {"scans": {"tiny": {"viewpoint_room": {"a": 0, "b": 0, "c": 1, "d": 1, "e": 2, "f": 2},
                                "objects": [{"id": 7, "room": objects_room}]}}}
    (root / "world.json").write_text(json.dumps(world))
    (root / "objects").mkdir(exist_ok=True)
    (root / "objects" / "tiny_a.json").write_text(json.dumps({"a": {"7": {"name": "lamp", "visible_pos": visible}}}))


# val_seen of the tiny world: three instructions of the gold path a-b-d (b-d is sqrt(5) m)
WALKS = {"2_0": ["a", "b", "d"],        # the gold path: success, never off it
         "2_1": ["a", "b", "c"],        # off at move 2, 2 + sqrt(5) m from d: a failure
         "2_2": ["a", "a", "b", "b"]}   # repeats collapse to a-b: short of d by sqrt(5) < 3 m, a success


def test_failure_modes_on_the_tiny_world(tiny):
    r = analysis.failure_modes(DataDir(tiny), "val_seen", WALKS)
    assert (r["n"], r["failures"]) == (3, 1) and r["sr"] == pytest.approx(2 / 3)
    dep = r["first_departure"]
    assert (dep["never"]["successes"], dep["2"]["successes"], dep["2"]["failures"]) == (1, 1, 1)
    assert sum(b["failures"] + b["successes"] for b in dep.values()) == 3
    assert dep["2"]["of_failures"] == 1.0 and dep["2"]["of_successes"] == 0.5 and dep["1"]["of_failures"] == 0.0
    # no world.json: no room-level analysis
    assert r["fail_goal_room"] is None and r["first_move"] is None
    text = analysis.format_failure_modes(r)
    assert "3 episodes, SR 0.667" in text and "| 2 | 1.000 | 0.500 |" in text and "goal's room" not in text
    with pytest.raises(ValueError, match="not an episode"):
        analysis.failure_modes(DataDir(tiny), "val_seen", {"9_0": ["a"]})


def test_failure_modes_with_a_world_json(tiny):
    view = int(DataDir(tiny).scan("tiny").nbr_view[0])  # a's only edge: the view towards b
    _tiny_world_json(tiny, objects_room=1, visible=[view])
    data = DataDir(tiny)
    r = analysis.failure_modes(data, "val_seen", WALKS)
    # the one failure ends at c, room 1, which is the goal d's room
    assert r["fail_goal_room"] == pytest.approx(1 / 3) and r["fail_other_room"] == 0.0
    move = r["first_move"]  # every walk's first move is the gold a -> b, whose view shows room 1's lamp
    assert move["episodes"] == 3 and move["right"] == 1.0
    assert move["view_shows_another_room"] == {"episodes": 3, "right": 1.0}
    assert move["view_shows_no_other_room"] == {"episodes": 0, "right": None}
    text = analysis.format_failure_modes(r)
    assert "failures ending in the goal's room: 0.333" in text and "shows another room (3 episodes)" in text
    scan = data.scan("tiny")
    world = json.loads((tiny / "world.json").read_text())
    assert analysis.shows_another_room(tiny, world, scan, "tiny", "a", "b")
    _tiny_world_json(tiny, objects_room=1, visible=[(view + 1) % 36])  # the lamp is seen, but not that way
    world = json.loads((tiny / "world.json").read_text())
    assert not analysis.shows_another_room(tiny, world, scan, "tiny", "a", "b")
    _tiny_world_json(tiny, objects_room=0, visible=[view])  # that way, but the lamp is of a's own room
    world = json.loads((tiny / "world.json").read_text())
    assert not analysis.shows_another_room(tiny, world, scan, "tiny", "a", "b")
    r = analysis.failure_modes(DataDir(tiny), "val_seen", {"2_0": ["a"]})  # stopped at the start
    assert r["first_departure"]["1"]["failures"] == 1 and r["first_move"]["right"] == 0.0
    assert r["first_move"]["view_shows_no_other_room"] == {"episodes": 1, "right": 0.0}


@pytest.fixture(scope="module")
def world():
    """The default synthetic world (the smoke config's), from the cache."""
    from vlndist.data.spec import DataSpec

    return DataSpec().resolve()


def test_with_test_gold_restores_the_world_gold(world, tiny, tmp_path):
    before = (world / "annotations" / "R2R_test.json").read_bytes()
    assert analysis.needs_test_gold(world, "test") and not analysis.needs_test_gold(world, "val_unseen")
    restored = DataDir(analysis.with_test_gold(world, tmp_path))
    gold = json.loads((world / "world.json").read_text())["episodes"]
    eps = restored.episodes("test")
    assert eps and len(eps) == len(DataDir(world).episodes("test"))
    assert all(list(e.path) == gold[str(e.path_id)]["path"] and len(e.path) > 1 for e in eps)
    assert all(e.distance == gold[str(e.path_id)]["distance"] for e in eps)
    assert not analysis.needs_test_gold(restored.root, "test")
    assert restored.episodes("val_unseen") == DataDir(world).episodes("val_unseen")  # the rest as it was
    assert (world / "annotations" / "R2R_test.json").read_bytes() == before  # the world is not touched
    # a real-format directory keeps no test gold: refused, and nothing to restore
    assert DataDir(tiny).episodes("test")[0].distance is None and not analysis.needs_test_gold(tiny, "test")
    with pytest.raises(ValueError, match="world.json"):
        analysis.with_test_gold(tiny, tmp_path / "tiny")


def test_failure_modes_of_gold_walks_on_the_synthetic_world(world):
    data = DataDir(world)
    eps = data.episodes("val_unseen")[:40]
    r = analysis.failure_modes(data, "val_unseen", {e.instr_id: list(e.path) for e in eps})
    assert r["sr"] == 1.0 and r["first_departure"]["never"]["successes"] == len(eps)
    assert r["fail_goal_room"] == 0.0 and r["first_move"]["right"] == 1.0
    assert r["first_move"]["episodes"] == len(eps)
    stay = analysis.failure_modes(data, "val_unseen", {e.instr_id: [e.start] for e in eps})
    room = json.loads((world / "world.json").read_text())["scans"]

    def dist(e):
        scan = data.scan(e.scan)
        return scan.distances[scan.index[e.start], scan.index[e.goal]]

    far = [e for e in eps if dist(e) >= 3.0]  # a stop at the start fails (SR: strictly under 3 m)
    same_room = [e for e in far if room[e.scan]["viewpoint_room"][e.start] == room[e.scan]["viewpoint_room"][e.goal]]
    assert far and stay["sr"] == pytest.approx(1 - len(far) / len(eps)) and stay["first_move"]["right"] == 0.0
    assert stay["first_departure"]["1"]["failures"] == len(far)
    assert stay["fail_goal_room"] == pytest.approx(len(same_room) / len(eps))
    assert stay["fail_other_room"] == pytest.approx((len(far) - len(same_room)) / len(eps))


# --- the sub-datasets of Table 3 ---------------------------------------------------------------------------
def test_repeated_entities_counts_a_noun_twice_plurals_included():
    nouns = frozenset({"door", "table", "kitchen"})
    assert analysis.repeated_entities("Walk past the table and stop at the second table.", nouns)
    assert analysis.repeated_entities("Go through the door, then through both doors.", nouns)
    assert not analysis.repeated_entities("Walk past the table into the kitchen.", nouns)
    assert not analysis.repeated_entities("walk walk walk", nouns)  # a repeated word that is no entity


def test_sub_splits_against_hand_values(tmp_path):
    """Four instructions: their membership by hand, and TL / SR / repeated-error rate pooled per subset."""
    from conftest import write_world

    from vlndist.data import DataDir

    line = {v: (0, 2 * i, 1.5) for i, v in enumerate("abcdefghi")}
    edges = list(zip("abcdefgh", "bcdefghi"))
    long_path = list("abcdefgh")  # 7 steps: a long trajectory
    episodes = [
        {"scan": "s", "path_id": 1, "path": long_path, "heading": 0.0, "distance": 14.0,
         "instructions": ["go to the kitchen then the other kitchen"]},  # 8 words, repeated entity
        {"scan": "s", "path_id": 2, "path": list("abc"), "heading": 0.0, "distance": 4.0,
         "instructions": ["walk ahead and stop by the old bed near here now please"]},  # 12 words (the longest)
        {"scan": "s", "path_id": 3, "path": list("ab"), "heading": 0.0, "distance": 2.0,
         "instructions": ["stop", "turn left at the stairs"]},
    ]
    data = DataDir(write_world(tmp_path / "w", "s", line, edges, {"val_seen": episodes}))
    eps = data.episodes("val_seen")
    assert [e.instr_id for e in eps] == ["1_0", "2_0", "3_0", "3_1"]
    records = [{"instr_id": "1_0", "tl": 14.0, "sr": 1.0, "repeated_errors": 0, "visited": 8},
               {"instr_id": "2_0", "tl": 6.0, "sr": 0.0, "repeated_errors": 2, "visited": 6},
               {"instr_id": "3_0", "tl": 2.0, "sr": 1.0, "repeated_errors": 0, "visited": 2},
               {"instr_id": "3_1", "tl": 4.0, "sr": 0.0, "repeated_errors": 1, "visited": 4}]
    out = analysis.sub_splits(data, "val_seen", records)
    sub = out["subsets"]
    assert sub["all"] == {"n": 4, "tl": 6.5, "sr": 0.5, "repeated_error_rate": 3 / 20}
    assert sub["repeated_entities"]["n"] == 1 and sub["repeated_entities"]["tl"] == 14.0
    assert sub["long_trajectories"] == {"n": 1, "tl": 14.0, "sr": 1.0, "repeated_error_rate": 0.0}
    # the longest 20% of 4 instructions: the single longest (12 words)
    assert out["long_instruction_words"] == 12 and sub["long_instructions"]["n"] == 1
    assert sub["long_instructions"]["repeated_error_rate"] == pytest.approx(2 / 6)
    table = analysis.format_sub_splits(out)
    assert "| long_trajectories | 1 | 14.000 | 1.000 | 0.000 |" in table
