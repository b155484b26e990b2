"""The reference agents and the synthetic world's floors: a learned policy's score must mean learning."""

from __future__ import annotations

import math

import pytest

from vlndist import metrics
from vlndist.baselines import make_agent, parse_instruction, run_agent
from vlndist.data import DataDir
from vlndist.eval.scoring import episode_record


def score(data, split, agent):
    episodes = {e.instr_id: e for e in data.episodes(split)}
    walks = run_agent(data, split, make_agent(agent, data), seed=0)
    return metrics.pool([episode_record(data, episodes[i], w) for i, w in walks.items()])


def test_parse_instruction():
    turns, landmark = parse_instruction("Turn left, walk past the sofa, take a slight right and stop next to the lamp.")
    assert turns == pytest.approx([-math.pi / 2, math.pi / 4])
    assert landmark == ["lamp"]
    turns, landmark = parse_instruction("Turn around and wait by the kitchen island")
    assert turns == pytest.approx([math.pi]) and landmark == ["kitchen", "island"]


def test_floors_on_the_default_synthetic_world(default_world):
    """The generator's defaults are settled with these floors (docs/SYNTHETIC_WORLD.md)."""
    default_world = DataDir(default_world[0])
    shortest = score(default_world, "val_unseen", "shortest")
    rand = score(default_world, "val_unseen", "random")
    rules = score(default_world, "val_unseen", "rules")
    assert shortest["sr"] == 1.0 and shortest["spl"] == pytest.approx(1.0)
    assert rand["sr"] <= 0.10
    assert rules["sr"] <= 0.40
    assert rules["sr"] > rand["sr"]  # the follower does read the instruction
