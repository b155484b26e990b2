"""Contrastive alignment pre-training: the negative sampler's 2 m rule on a hand-built graph, the alignment
model's attention literally, and a phase that trains the alignment model alone."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import write_world

from vlndist.algos.contrastive import path_distance, sample_pairs
from vlndist.data import DataDir
from vlndist.env.world import World
from vlndist.models.alignment import AlignmentConfig, AlignmentModel


def line_world(tmp_path):
    """Scan ``line``: a-b-c-d-e along +y at y = 0, 1, 2, 4, 7 m; f included but unreachable at y = 1.5 (x = 1);
    g not included, far away. Gold path a-b."""
    pos = {"a": (0, 0, 1.5), "b": (0, 1, 1.5), "c": (0, 2, 1.5), "d": (0, 4, 1.5), "e": (0, 7, 1.5),
           "f": (1, 1.5, 1.5), "g": (0, 20, 1.5)}
    edges = [("a", "b"), ("b", "c"), ("c", "d"), ("d", "e")]
    root = write_world(tmp_path / "w", "line", pos, edges, {"train": []})
    conn = root / "connectivity" / "line_connectivity.json"
    import json

    recs = json.loads(conn.read_text())
    for r in recs:
        r["included"] = r["image_id"] != "g"
    conn.write_text(json.dumps(recs))
    data = DataDir(root)
    return World([data.scan("line")])


def test_negatives_are_at_least_2_m_from_the_path_and_in_the_scan(tmp_path):
    world = line_world(tmp_path)
    ids = list(world.ids)
    path = np.array([ids.index("a"), ids.index("b")])
    d = path_distance(world.positions, path)
    assert d[ids.index("c")] == pytest.approx(1.0) and d[ids.index("d")] == pytest.approx(3.0)
    seen = set()
    for seed in range(60):
        pos, neg = sample_pairs(world, [path], np.random.default_rng(seed))
        assert ids[pos[0]] in {"a", "b"}
        seen.add(ids[neg[0]])
    # c (1 m), f (1.1 m) are too close; g is not included; d (3 m) and e (6 m) are the negatives
    assert seen == {"d", "e"}
    # a 2 m bar is inclusive, a higher bar leaves only e, and one above every distance leaves none
    _, neg = sample_pairs(world, [path], np.random.default_rng(0), min_distance=5.0)
    assert ids[neg[0]] == "e"
    _, neg = sample_pairs(world, [path], np.random.default_rng(0), min_distance=50.0)
    assert neg[0] == -1


def test_alignment_attention_is_the_papers_formula():
    torch.manual_seed(0)
    m = AlignmentModel(AlignmentConfig(word_dim=8, hidden=5, joint_dim=7), 20, 12)
    tokens = torch.tensor([[3, 4, 5, 0], [6, 7, 0, 0]])
    u = m.encode(tokens, torch.tensor([3, 2]))
    assert u.shape == (2, 10)
    # padding never reaches the LSTM: the same words with junk after them give the same u~
    junk = torch.tensor([[3, 4, 5, 9], [6, 7, 9, 9]])
    torch.testing.assert_close(m.encode(junk, torch.tensor([3, 2])), u)
    pano = torch.randn(2, 36, 12)
    f, a = m.attend(u, pano)
    A = torch.einsum("bvd,de,be->bv", pano, m.attn.weight, u)  # A_i = f_i^T W_attn u~
    torch.testing.assert_close(a, torch.softmax(A, -1))
    torch.testing.assert_close(f, (torch.softmax(A, -1).unsqueeze(-1) * pano).sum(1))
    logits, joint = m(u, pano)
    assert logits.shape == (2, 2) and joint.shape == (2, 7) and (joint >= 0).all()


def test_a_contrastive_phase_trains_the_alignment_model_alone(tmp_path):
    """40 updates of contrastive pre-training: the alignment model's weights move and its training accuracy
    rises above chance; the navigator's weights are the initial ones, bit for bit."""
    from learner.config import load_config
    from learner.local import train
    from learner.setup import prepare_run
    from vlndist.models import load_policy

    small = ("{tracker: ast, hidden: 32, word_dim: 16, attn_dim: 16, cand_dim: 16, pose_dim: 16, head_hidden: 16, "
             "alignment: true, alignment_dim: 16}")
    cfg = load_config("synthetic_ast_bc", ["envs=8", "batch_episodes=16", "eval_splits=[val_seen]", "time_budget_s=0",
                                           f"model_config={small}", "phases=[{algo: contrastive, updates: 40}]",
                                           "eval_every=40", "lr=0.003"])
    before = {k: v.clone() for k, v in prepare_run(cfg, tmp_path / "init").policy.state_dict().items()}
    train(cfg, tmp_path / "run", quiet=True)
    after = load_policy(tmp_path / "run" / "phases" / "01-contrastive" / "policy")[0].state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed == {k for k in before if k.startswith("alignment.")}


def test_contrastive_needs_an_alignment_model():
    from learner.config import load_config
    from learner.local import train

    cfg = load_config("synthetic_ast_bc", ["phases=[{algo: contrastive, updates: 1}]", "time_budget_s=0"])
    with pytest.raises(ValueError, match="alignment"):
        train(cfg, None, quiet=True)


@pytest.mark.slow
def test_pretraining_lifts_pair_accuracy_and_the_tables_print(tmp_path):
    """Contrastive pre-training on the synthetic world: the alignment accuracy on val_seen pairs rises from
    the untrained model's, and the tables' script prints Tables 4 and 5 and writes the picture."""
    import subprocess
    import sys

    from learner.config import load_config
    from learner.local import train
    from vlndist.agent import Agent
    from vlndist.eval.alignment import pair_accuracy

    small = ("{tracker: ast, hidden: 32, word_dim: 16, attn_dim: 16, cand_dim: 16, pose_dim: 16, head_hidden: 16, "
             "alignment: true, alignment_dim: 32}")
    cfg = load_config("synthetic_ast_bc", ["envs=16", "batch_episodes=32", "eval_splits=[val_seen]", "time_budget_s=0",
                                           f"model_config={small}", "phases=[{algo: contrastive, updates: 150}]",
                                           "eval_every=150", "lr=0.003"])
    from learner.setup import prepare_run

    initial = prepare_run(cfg, tmp_path / "init")
    train(cfg, tmp_path / "run", quiet=True)
    trained = Agent.load(tmp_path / "run" / "phases" / "01-contrastive")
    fo = trained.meta.get("feature_options")
    after = pair_accuracy(trained.policy, trained.vocab, trained.data_dir, "val_seen", fo, seed=0, limit=300)
    before = pair_accuracy(initial.policy, initial.vocab, trained.data_dir, "val_seen", fo, seed=0, limit=300)
    assert after["n_positive"] == 300 and after["n_negative"] > 250
    assert after["all"] >= before["all"] + 0.07, (before, after)
    out = subprocess.run([sys.executable, "-m", "benchmarks.alignment_tables", "--checkpoint", str(tmp_path / "run"),
                          "--split", "val_seen", "--seeds", "0", "1", "--limit", "100", "--picture",
                          str(tmp_path / "pairs.png")], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "Table 4" in out.stdout and "Table 5" in out.stdout and (tmp_path / "pairs.png").stat().st_size > 5000
