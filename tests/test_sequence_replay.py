"""SAC-discrete on R2D2 sequences: rollout workers store the recurrent state, the learner trains on burn-in
windows started from it, and the TD errors' priorities go back to a prioritized replay."""

from __future__ import annotations

import collections
from pathlib import Path

import numpy as np
import pytest
import torch

from learner.config import load_config

ROOT = Path(__file__).resolve().parents[1]
AST = {"tracker": "ast", "word_dim": 16, "hidden": 16, "latent": 8, "angle_dim": 16, "pose_dim": 8, "attn_dim": 8,
       "cand_dim": 8, "head_hidden": 8}
STRIDE = 2


def _worker_and_learner(world, model_config, stride=STRIDE, episodes=8):
    """A rollout worker storing its state every ``stride`` decisions, its episodes, and a learner whose policy
    holds the worker's weights."""
    from actors.rollout import RolloutWorker, WorkerSpec
    from learner.config import TrainConfig
    from learner.learner import Learner
    from vlndist.data import DataDir
    from vlndist.data.features import FeatureStore
    from vlndist.data.tokenizer import Vocabulary
    from vlndist.env.config import EnvConfig
    from vlndist.models import build_policy

    data = DataDir(world)
    vocab = Vocabulary.build(e.instruction for e in data.episodes("train"))
    env = EnvConfig(action_space="panoramic", max_steps=10)
    torch.manual_seed(0)
    worker = RolloutWorker(WorkerSpec(str(data.root), "train", 4, env, "avast", model_config, vocab, {"dim": 32},
                                      seed=0, state_stride=stride))
    # mostly the teacher's moves (an untrained policy stops at once), every decision through the policy
    records = [e.record for e in worker.run(episodes, "dagger", beta=0.8)][:episodes]
    policy = build_policy("avast", model_config, len(vocab), 32)
    policy.load_state_dict(worker.policy.state_dict())
    config = TrainConfig(model="avast", phases=[{"algo": "sac", "updates": 1}])
    learner = Learner(policy, data, "train", env, vocab, FeatureStore.open(data.root, "objects", dim=32), 8, lr=1e-3,
                      config=config, algorithms=("sac",))
    return worker, learner, records


@pytest.mark.parametrize("tracker", ["ast", "avast"])
def test_a_window_evaluated_from_the_stored_state_gives_the_logits_of_the_whole_episode(default_world, tracker):
    """The worker stores the state before decisions 0, s, 2s, ...; evaluating decisions [k s, T) from row k of
    it gives the logits of evaluating the whole episode from step 0 (up to float16 storage), which are the
    acting policy's (its behaviour log-probabilities)."""
    _, learner, records = _worker_and_learner(default_world[0], {**AST, "tracker": tracker})
    policy = learner.policy.eval()
    records = [r for r in records if r.steps > STRIDE][:4]
    assert records and all(r.state_stride == STRIDE for r in records)
    assert all(r.recurrent_state.shape == (-(-r.steps // STRIDE), 2 * AST["hidden"]) for r in records)
    with torch.no_grad():
        whole = learner.batch(records)
        full = whole.evaluate(policy).logits
        actions = np.stack([np.pad(r.actions.astype(np.int64), (0, full.shape[1] - r.steps)) for r in records])
        logp = torch.log_softmax(full, -1).gather(-1, torch.from_numpy(actions)[..., None])[..., 0]
        for i, r in enumerate(records):
            np.testing.assert_allclose(logp[i, : r.steps].numpy(), r.behaviour_logp, atol=1e-4)
        s = STRIDE
        windows = np.array([[s, r.steps, s, 1] for r in records])
        part = learner.batch(records, windows=windows)
        assert part.burn_in is not None and part.burn_in.inputs is None and bool(part.burn_in.has_stored.all())
        window = part.evaluate(policy).logits
    for i, r in enumerate(records):
        a, b = full[i, s: r.steps], window[i, : r.steps - s]
        C = min(a.shape[-1], b.shape[-1])
        finite = torch.isfinite(a[:, :C])
        assert torch.equal(finite, torch.isfinite(b[:, :C]))
        torch.testing.assert_close(b[:, :C][finite], a[:, :C][finite], atol=2e-2, rtol=1e-2)
    # the initial state instead of the stored one changes them: the stored state carries the episode so far
    zero = learner.batch(records, windows=np.array([[s, r.steps, s, -1] for r in records]))
    with torch.no_grad():
        other = zero.evaluate(policy).logits
    assert not torch.allclose(torch.nan_to_num(other[:, 0], neginf=0), torch.nan_to_num(window[:, 0], neginf=0), atol=1e-3)


def test_sac_trains_on_burn_in_windows_that_start_at_the_stored_state(default_world):
    """The replay's windows reach the learner as they were sampled: each row holds the window's decisions
    (actions, env steps), its burn-in starts at the stored state the sampler named and covers the decisions
    before the window, and a window cut before its episode's end bootstraps from the next state. The loss
    covers the window alone: burning in from the episode start or starting from the stored state gives the
    same SAC loss (the burn-in steps add no terms), and another window gives another."""
    from vlndist.replay import RecurrentReplay

    _, learner, records = _worker_and_learner(default_world[0], AST)
    policy, sac = learner.policy.eval(), learner.algorithm("sac")
    replay = RecurrentReplay(10_000, seed=1)
    replay.extend(records)
    length, burn_in = 3, 2
    sample = replay.sample_sequences(8, length, burn_in)
    batch = learner.batch(sample.records, sac.fields, bootstrap=True, windows=sample.windows)
    burn = batch.burn_in
    assert burn is not None
    for i, (sl, row) in enumerate(zip(sample.slices, sample.state_index.tolist())):
        rec, L = sl.record, sl.end - sl.start
        assert row == sl.burn_in_start // STRIDE and sl.burn_in_start <= max(sl.start - burn_in, 0)
        assert int(batch.valid[i].sum()) == L and bool(batch.valid[i, :L].all())
        assert batch.fields["actions"][i, :L].tolist() == rec.actions[sl.start: sl.end].tolist()
        assert batch.obs["steps"][i, :L].tolist() == list(range(sl.start, sl.end))
        assert int(burn.steps[i]) == sl.start - sl.burn_in_start and bool(burn.has_stored[i])
        torch.testing.assert_close(burn.stored[i], torch.from_numpy(rec.recurrent_state[row].astype(np.float32)))
        if sl.end < rec.steps:
            assert bool(batch.bootstrap[i, L]) and batch.obs["steps"][i, L] == sl.end
    if burn.inputs is not None:
        assert burn.inputs.lead[1] == int(burn.steps.max())

    def sac_loss(windows):
        b = learner.batch(records, sac.fields, bootstrap=True, windows=windows)
        with torch.no_grad():
            _, stats = sac.loss(b, b.evaluate(policy), policy)
        return stats["sac_critic"], sac.priorities

    long = [r for r in records if r.steps >= 2 * STRIDE + 1]
    assert long
    records = long
    s = 2 * STRIDE
    from_start = sac_loss(np.array([[s, r.steps, 0, -1] for r in records]))
    from_state = sac_loss(np.array([[s, r.steps, s, 2] for r in records]))
    whole = sac_loss(np.array([[0, r.steps, 0, -1] for r in records]))
    assert float(from_start[0]) == pytest.approx(float(from_state[0]), rel=1e-2, abs=1e-4)
    np.testing.assert_allclose(from_start[1], from_state[1], rtol=1e-2, atol=1e-4)
    assert float(whole[0]) != pytest.approx(float(from_start[0]), rel=1e-3)
    # burn-in runs without gradient: a loss on a window that starts after its burn-in reaches no encoder weight
    # through the initial state (g_tau0 only feeds the state the burn-in replaces)
    policy.train()
    b = learner.batch(records, sac.fields, bootstrap=True, windows=np.array([[s, r.steps, 0, -1] for r in records]))
    loss, _ = sac.loss(b, b.evaluate(policy), policy)
    policy.zero_grad(set_to_none=True)
    loss.backward()
    assert policy.g_tau0.weight.grad is None or float(policy.g_tau0.weight.grad.abs().max()) == 0.0
    assert float(policy.q1_head.out.weight.grad.abs().max()) > 0


def test_priorities_from_the_td_errors_go_back_and_change_what_is_sampled(default_world):
    """An update on a prioritized sample scales the loss by the importance weights and writes each sequence's
    R2D2 priority back (eta max + (1 - eta) mean of its TD errors); an episode whose priority is then set high
    is drawn far more often than uniformly."""
    from learner.loop import train_on_replay
    from vlndist.algos.sac_discrete import sequence_priorities
    from vlndist.replay import RecurrentReplay

    td = torch.tensor([[1.0, 3.0, 0.0], [2.0, 2.0, 9.0]])
    valid = torch.tensor([[True, True, False], [True, True, True]])
    torch.testing.assert_close(sequence_priorities(td, valid, 0.9), torch.tensor([0.9 * 3 + 0.1 * 2, 0.9 * 9 + 0.1 * 13 / 3]))

    _, learner, records = _worker_and_learner(default_world[0], AST)
    config = load_config(ROOT / "configs" / "synthetic_avast_sac.yaml",
                         ["replay_sequence_length=3", "replay_burn_in=2", f"replay_state_stride={STRIDE}",
                          "replay_prioritized=true", "replay_priority_alpha=1.0", "replay_priority_beta=1.0",
                          "batch_episodes=6", "demo_episodes=0"])
    replay = RecurrentReplay(10_000, prioritized=True, alpha=1.0, seed=2)
    ids = replay.extend(records)
    replay.update_priorities(ids, np.arange(1, len(ids) + 1, dtype=float))  # unequal: weights below 1
    before = replay.stats["priority_updates"]
    drawn = RecurrentReplay.from_state_dict(replay.state_dict()).sample_sequences(6, 3, 2, 1.0)  # what the update draws
    assert not np.allclose(drawn.weights, 1.0)
    stats = train_on_replay(config, learner, replay, "sac", {"sync_target": True})
    assert "train/sac_critic" in stats and stats["replay/priority_mean"] > 0
    assert replay.stats["priority_updates"] == before + 6 and learner.priorities.shape == (6,)
    stored = [r.priority for r in replay.records()]  # FIFO order: the order of ids
    for rid, p in dict(zip(drawn.ids.tolist(), learner.priorities.tolist())).items():  # a repeated id: the last wins
        assert stored[ids.index(rid)] == pytest.approx(p)

    # the importance weights scale every term of the loss
    sac = learner.algorithm("sac")
    b = learner.batch(records[:4], sac.fields, bootstrap=True)
    with torch.no_grad():
        out = b.evaluate(learner.policy)
        plain = sac.loss(b, out, learner.policy)[1]["sac_critic"]
        b.weights = torch.full((4,), 0.5)
        halved = sac.loss(b, out, learner.policy)[1]["sac_critic"]
    assert float(halved) == pytest.approx(0.5 * float(plain), rel=1e-5)

    replay.update_priorities(ids, np.ones(len(ids)))
    replay.update_priorities([ids[3]], [50.0])
    counts = collections.Counter(replay.sample_sequences(3000, 3, 2).ids.tolist())
    uniform = 3000 / len(ids)
    assert counts[ids[3]] > 5 * uniform and counts[ids[3]] / 3000 == pytest.approx(50 / 55, abs=0.03)


def test_replay_keys_are_validated_and_name_themselves():
    smoke = ROOT / "configs" / "smoke.yaml"
    sac = ROOT / "configs" / "synthetic_avast_sac.yaml"
    cases = [
        (smoke, ["replay_sequence_length=-1"], "replay_sequence_length=-1 is invalid: expected an int >= 0"),
        (sac, ["replay_burn_in=2"], "replay_burn_in=2 is invalid: expected 0 with replay_sequence_length=0"),
        (sac, ["replay_prioritized=1"], "replay_prioritized=1 is invalid: expected true or false"),
        (sac, ["replay_priority_beta=1.5"], "replay_priority_beta=1.5 is invalid: expected a number in"),
        (sac, ["replay_priority_eta=-0.1"], "replay_priority_eta=-0.1 is invalid: expected a number in"),
        (sac, ["replay_priority_alpha=-1"], "replay_priority_alpha=-1 is invalid: expected a finite number >= 0"),
        (ROOT / "configs" / "synthetic_tree_sac.yaml", ["replay_sequence_length=4", "replay_state_stride=2"],
         "replay_state_stride=2 is invalid: expected 0 for model='tree_transformer' (it has no recurrent state"),
        (ROOT / "configs" / "synthetic_avast_dagger.yaml", ["replay_prioritized=true"],
         "replay_prioritized=True is invalid: expected false with a dagger phase"),
    ]
    for path, overrides, message in cases:
        with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
            load_config(path, overrides)
    cfg = load_config(sac, ["replay_sequence_length=4", "replay_burn_in=4", "replay_state_stride=2",
                            "replay_prioritized=true"])
    assert cfg.sac_config.priority_eta == 0.9
    from learner.loop import replay_options

    assert replay_options(cfg)["prioritized"] is True and replay_options(cfg)["alpha"] == 0.6


def test_avast_sac_trains_end_to_end_on_sequences_with_burn_in_and_priorities(tmp_path):
    """A few local updates of an AST SAC config with stored states, burn-in windows and priorities: the
    run finishes, its replay snapshot holds the workers' stored states and the learner's priorities."""
    from benchmarks.harness import QUICK_WORLD
    from learner.checkpoint import load_checkpoint
    from learner.local import train

    cfg = load_config(ROOT / "configs" / "synthetic_avast_sac.yaml", [
        f"synthetic={QUICK_WORLD}", "time_budget_s=0", "envs=4", "batch_episodes=4", "eval_every=1000",
        "checkpoint_every=4", "eval_limit=8", "eval_splits=[val_seen]", "demo_episodes=4", "torch_threads=1",
        f"model_config={AST}", "feature_dim=32", "phases=[{algo: bc, updates: 1}, {algo: sac, updates: 3}]",
        "replay_sequence_length=3", "replay_burn_in=2", f"replay_state_stride={STRIDE}", "replay_prioritized=true"])
    results = train(cfg, tmp_path / "run", quiet=True)
    assert 0.0 <= results["val_seen"]["sr"] <= 1.0
    replay = load_checkpoint(tmp_path / "run")[1]["replay"]
    assert replay.config["prioritized"] and replay.stats["priority_updates"] == 3 * 4
    agent = list(replay.records())
    stored = [r for r in agent if r.recurrent_state is not None]
    assert all(r.state_stride == STRIDE and len(r.recurrent_state) == -(-r.steps // STRIDE) for r in stored)
    # all but the episodes the teacher began in the BC phase (acted without the policy's state)
    assert len(stored) >= len(agent) - cfg.envs > 0
    assert all(r.recurrent_state is None for r in replay.records(demo=True))  # teacher episodes: no policy state
    assert len({r.priority for r in agent}) > 1


def test_the_ray_replay_client_samples_windows_and_takes_priorities(local_ray, tmp_path):
    """Ray mode's replay client has the local replay's sequence and priority calls (ids and floats go over)."""
    from actors.remote import make_replay_server
    from actors.replay_client import RemoteReplay
    from vlndist.replay import EpisodeRecord

    rng = np.random.default_rng(0)
    recs = [EpisodeRecord(episode=i, instr_id=f"{i}_0", viewpoints=rng.integers(0, 9, 7), actions=rng.integers(0, 5, 6),
                          behaviour_logp=np.zeros(6), rewards=np.zeros(6), oracle_actions=np.zeros(6),
                          policy_version=0, recurrent_state=rng.normal(size=(3, 4)), state_stride=2) for i in range(4)]
    counters = {"replay/restarts": 0, "replay/lost_steps": 0, "replay/lost_episodes": 0}
    rr = RemoteReplay(lambda: make_replay_server({"capacity_steps": 1000, "prioritized": True, "alpha": 1.0},
                                                 str(tmp_path / "r")), 3, lambda *a: None, counters)
    rr.extend(recs)
    batch = rr.sample_sequences(8, 3, 2)
    assert batch.windows.shape == (8, 4) and (batch.windows[:, 3] == batch.windows[:, 2] // 2).all()
    assert rr.update_priorities([0, 1, 2, 3], [0.0, 0.0, 0.0, 100.0]) == 4
    assert collections.Counter(rr.sample_episodes(200).ids.tolist())[3] > 190
    rr.shutdown()
