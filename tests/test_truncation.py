"""One meaning of truncation everywhere: STOP terminates an episode (and earns the terminal reward); running
out of decisions truncates it (no terminal reward), and every algorithm's target bootstraps a truncated
episode from the value of the state it was cut off in: the Gymnasium env, BatchEnv's rewards, the learner's
batch, REINFORCE's returns and SAC-discrete's TD targets."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vlndist.algos.reinforce import discounted_returns
from vlndist.algos.sac_discrete import td_targets
from vlndist.data import DataDir
from vlndist.env.batch import BatchEnv
from vlndist.env.config import EnvConfig


def first_move(obs) -> np.ndarray:
    """Per slot the first valid candidate that is not STOP (every start of the default world has one)."""
    mask = obs["action_mask"].copy()
    mask[np.arange(len(mask)), obs["stop_index"]] = False
    assert mask.any(axis=1).all()
    return mask.argmax(axis=1)


@pytest.mark.parametrize("reward", ["combined", "tree_ndtw", "distance"])
def test_running_out_of_decisions_truncates_without_the_terminal_reward(default_world, reward):
    data = DataDir(default_world[0])
    rewards = {}
    for budget in (3, 4):  # the same moves; with budget 3 the third one ends the episode
        env = BatchEnv(data, "val_seen", 4, EnvConfig(reward=reward, max_steps=budget), autoreset=False)
        obs = env.reset(seed=0)
        out = []
        for t in range(3):
            obs, r, done, _ = env.step(first_move(obs))
            out.append(r.copy())
            assert done.all() == (t == 2 and budget == 3) and env.truncated.all() == (t == 2 and budget == 3)
        rewards[budget] = np.stack(out)
    np.testing.assert_allclose(rewards[3], rewards[4])  # the cut-off step earns the move's reward alone


def test_stop_terminates_and_earns_the_terminal_reward(default_world):
    env = BatchEnv(DataDir(default_world[0]), "val_seen", 4, EnvConfig(reward="combined", max_steps=5), autoreset=False)
    obs = env.reset(seed=0)
    obs, r, done, finished = env.step(np.asarray(obs["stop_index"]))
    assert done.all() and not env.truncated.any()
    # "combined": the terminal reward of a STOP short of the goal is -2 (and the STOP step has no move reward)
    by_slot = {rec["slot"]: rec["metrics"]["sr"] for rec in finished.records()}
    failed = [b for b, sr in by_slot.items() if sr == 0]
    assert failed and np.allclose(r[failed], -2.0)


def test_the_gymnasium_env_reports_the_same_end(default_world):
    import gymnasium

    import vlndist  # noqa: F401 - registers the env id

    env = gymnasium.make(vlndist.ENV_ID, data_dir=default_world[0], split="val_seen", max_steps=2, reward="combined")
    obs, info = env.reset(seed=0)
    rewards = []
    for _ in range(2):
        mask = obs["action_mask"].astype(bool).copy()
        mask[int(info["stop_action"])] = False
        obs, r, terminated, truncated, info = env.step(int(np.flatnonzero(mask)[0]))
        rewards.append(r)
    assert truncated and not terminated
    assert all(abs(r) < 2.0 for r in rewards)  # +-1 and a change of nDTW, no terminal -2 / 2 + 2 nDTW
    obs, info = env.reset(seed=1)
    obs, r, terminated, truncated, info = env.step(int(info["stop_action"]))
    assert terminated and not truncated and r == -2.0


def test_returns_and_td_targets_bootstrap_a_truncated_episode_and_stop_at_a_terminal_one():
    rewards = torch.tensor([[1.0, 2.0, 0.0], [1.0, 2.0, 0.0]])
    valid = torch.tensor([[True, True, False], [True, True, False]])
    boot = torch.tensor([[False, False, True], [False, False, False]])  # row 0 truncated, row 1 stopped
    values = torch.tensor([[0.0, 0.0, 10.0], [0.0, 0.0, 10.0]])
    g = discounted_returns(rewards, valid, 0.5, boot, values)
    torch.testing.assert_close(g, torch.tensor([[1 + 0.5 * (2 + 0.5 * 10), 2 + 0.5 * 10, 10.0], [2.0, 2.0, 0.0]]))
    assert torch.equal(discounted_returns(rewards, valid, 0.5), torch.tensor([[2.0, 2.0, 0.0], [2.0, 2.0, 0.0]]))
    v = torch.tensor([[3.0, 4.0, 10.0], [3.0, 4.0, 10.0]])
    y = td_targets(rewards, v, valid, 0.5, boot)
    torch.testing.assert_close(y, torch.tensor([[1 + 0.5 * 4, 2 + 0.5 * 10, 0.0], [1 + 0.5 * 4, 2.0, 0.0]]))


def test_the_learner_batch_holds_the_state_a_truncated_episode_was_cut_off_in(default_world):
    from actors.rollout import RolloutWorker, WorkerSpec
    from learner.learner import Learner
    from vlndist.data.features import FeatureStore
    from vlndist.data.tokenizer import Vocabulary
    from vlndist.models import build_policy

    data = DataDir(default_world[0])
    vocab = Vocabulary.build(e.instruction for e in data.episodes("train"))
    env = EnvConfig(max_steps=4)
    mc = {"hidden": 16, "heads": 2, "language_layers": 1, "cross_layers": 1, "ffn": 32}
    torch.manual_seed(0)
    worker = RolloutWorker(WorkerSpec(str(data.root), "train", 8, env, "tree_transformer", mc, vocab, {"dim": 32}))
    records = [e.record for e in worker.run(8, "sample")][:8]
    learner = Learner(build_policy("tree_transformer", mc, len(vocab), 32), data, "train", env, vocab,
                      FeatureStore.open(data.root, "objects", dim=32), 8)
    batch = learner.batch(records, ("actions",), bootstrap=True)
    T = max(r.steps for r in records)
    assert batch.valid.shape == (8, T + 1) and not batch.valid[:, T].any()
    stop_at_end = [int(r.actions[-1]) == int(batch.obs["stop_index"][i, r.steps - 1]) for i, r in enumerate(records)]
    assert any(stop_at_end) and not all(stop_at_end)  # both kinds of ending among the sampled episodes
    for i, r in enumerate(records):
        assert bool(batch.bootstrap[i].any()) == (not stop_at_end[i]) == (r.steps == 4)
        if not stop_at_end[i]:
            assert bool(batch.bootstrap[i, r.steps]) and not batch.valid[i, r.steps]
            # the bootstrap state is where the episode ended
            assert learner.env.world.vp_local[batch.obs["viewpoint"][i, r.steps]] == r.viewpoints[-1]
    stats = learner.update(records, "reinforce")
    assert np.isfinite(stats["train/reinforce_loss"])
