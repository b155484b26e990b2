"""The external memory of AST / AVAST (``memory: true``): write and read on hand-made tensors (the attention
weights and the shapes), the slots' order and their cap, evaluate == acting with memory on, stored states,
the whole rollout path through the served batch forward."""

from __future__ import annotations

import pytest
import torch

from vlndist.models.avast import tile_angle
from test_avast import SMALL, B, C, D, V, make_inputs, make_model, make_tokens, outputs_close

MEM = dict(memory=True, memory_dim=6, memory_slots=4)


def test_write_attends_the_views_with_the_text_state_and_appends_one_slot():
    m = make_model("ast", **MEM)
    text = torch.randn(B, SMALL["hidden"])
    pano, angle = torch.randn(B, 36, D), torch.randn(B, 36, 4)
    slots, count = torch.zeros(B, 4, 6), torch.zeros(B)
    slots, count, m_t, alpha = m.memory_write(text, pano, angle, slots, count)
    assert slots.shape == (B, 4, 6) and m_t.shape == (B, 6) and alpha.shape == (B, 36)
    torch.testing.assert_close(alpha.sum(-1), torch.ones(B))
    # the literal 3.1.1: keys of the [feature; tiled angle] views, the text state's query
    views = torch.cat([pano, tile_angle(angle, SMALL["angle_dim"] // 4)], -1)
    w_k = torch.cat([m.mem_view_key.feat.weight, m.mem_view_key.angle.weight], dim=1)
    q = m.mem_view_query(text)
    want = torch.softmax(((views @ w_k.T) @ q.unsqueeze(-1)).squeeze(-1) * SMALL["attn_dim"] ** -0.5, -1)
    torch.testing.assert_close(alpha, want, atol=1e-5, rtol=1e-5)
    f = (alpha.unsqueeze(-2) @ pano).squeeze(-2)
    fa = (alpha.unsqueeze(-2) @ angle).squeeze(-2).repeat(1, SMALL["angle_dim"] // 4)
    torch.testing.assert_close(m_t, torch.tanh(m.mem_write(torch.cat([f, fa, text], -1))), atol=1e-6, rtol=0)
    assert count.tolist() == [1.0] * B
    torch.testing.assert_close(slots[:, 0], m_t)
    assert (slots[:, 1:] == 0).all()


def test_slots_fill_in_order_then_drop_the_oldest():
    m = make_model("ast", **MEM)
    slots, count = torch.zeros(1, 4, 6), torch.zeros(1)
    written = []
    for _ in range(6):
        slots, count, m_t, _ = m.memory_write(torch.randn(1, SMALL["hidden"]), torch.randn(1, 36, D),
                                              torch.randn(1, 36, 4), slots, count)
        written.append(m_t[0])
    assert count.item() == 4
    torch.testing.assert_close(slots[0], torch.stack(written[-4:]))  # the last four, oldest first


def test_read_attends_only_filled_slots_and_projects_back_to_the_query_size():
    m = make_model("ast", **MEM)
    belief = torch.randn(B, m.belief_dim)
    slots = torch.randn(B, 4, 6)
    count = torch.tensor([1.0, 3.0, 4.0])
    hm, cm = torch.zeros(B, 6), torch.zeros(B, 6)
    out, hm2, cm2, beta = m.memory_read(belief, slots, count, hm, cm)
    assert out.shape == belief.shape and hm2.shape == (B, 6) and beta.shape == (B, 4)
    assert beta[0, 1:].eq(0).all() and beta[1, 3] == 0 and (beta[2] > 0).all()
    torch.testing.assert_close(beta.sum(-1), torch.ones(B))
    r = (beta.unsqueeze(-2) @ slots).squeeze(-2)
    h_ref, c_ref = m.mem_lstm(r, (hm, cm))
    torch.testing.assert_close(hm2, h_ref)
    torch.testing.assert_close(out, m.mem_out(torch.cat([h_ref, belief], -1)))
    # one filled slot: the readout is that slot whatever the query
    torch.testing.assert_close(r[0], slots[0, 0])


@pytest.mark.parametrize("tracker", ["ast", "avast"])
@pytest.mark.parametrize("train", [False, True])
def test_evaluate_equals_acting_with_memory(tracker, train):
    T = 6  # more steps than slots: the cap is re-evaluated exactly too
    model = make_model(tracker, **MEM).train(train)
    lang = model.encode_language(*make_tokens())
    xs = make_inputs((B, T))
    with torch.no_grad():
        ev = model.evaluate(lang, xs, torch.ones(B, T, dtype=torch.bool))
        state, steps = None, []
        for t in range(T):
            steps.append(model.act(lang, state, xs.select((slice(None), t))))
            state = steps[-1].state
    assert len(state) == 6 and state[2].shape == (B, 4, 6) and state[3].tolist() == [4.0] * B
    for t, out in enumerate(steps):
        sliced = type(ev)(ev.logits[:, t], ev.value[:, t], ev.q1[:, t], ev.q2[:, t], out.state,
                          {k: v[:, t] for k, v in ev.aux.items()})
        outputs_close(sliced, out)


def test_an_out_of_range_slot_count_is_clamped_not_nan():
    """A state from outside (a client's) with a count below 0, fractional or above the slots gives finite
    logits, as the in-range count it is clamped to."""
    model = make_model("ast", **MEM).eval()
    lang = model.encode_language(*make_tokens())
    x = make_inputs()
    with torch.no_grad():
        h, c, slots, count, hm, cm = model.initial_state(lang)
        ref = model.act(lang, (h, c, slots, count, hm, cm), x).logits
        for bad in (-1.0, 0.4, 99.0):
            out = model.act(lang, (h, c, slots, torch.full_like(count, bad), hm, cm), x).logits
            assert not torch.isnan(out).any()
        torch.testing.assert_close(model.act(lang, (h, c, slots, torch.full_like(count, -1.0), hm, cm), x).logits, ref)


def test_memory_changes_the_decision_and_every_memory_parameter_learns():
    torch.manual_seed(0)
    model = make_model("ast", **MEM).train()
    lang = model.encode_language(*make_tokens())
    xs = make_inputs((B, 3))
    out = model.evaluate(lang, xs, torch.ones(B, 3, dtype=torch.bool))
    loss = out.logits.masked_fill(torch.isinf(out.logits), 0).sum() + out.value.sum()
    loss.backward()
    for name, p in model.named_parameters():
        if name.startswith("mem_"):
            assert p.grad is not None and p.grad.abs().sum() > 0, name
    plain = make_model("ast")
    assert sum(p.numel() for p in model.parameters()) > sum(p.numel() for p in plain.parameters())


def test_state_vector_round_trips_with_memory():
    model = make_model("avast", **MEM).eval()
    lang = model.encode_language(*make_tokens())
    xs = make_inputs((B, 3))
    with torch.no_grad():
        state = model.evaluate(lang, xs, torch.ones(B, 3, dtype=torch.bool)).state
        vec = model.state_vector(state)
        back = model.state_from_vector(vec, lang)
    assert vec.shape == (B, 2 * 16 + 4 * 6 + 1 + 2 * 6)
    for a, b in zip(state, back):
        torch.testing.assert_close(a, b)
    with pytest.raises(ValueError, match="stored avast state"):
        model.state_from_vector(vec[:, :-1], lang)


def test_config_checks_the_memory_options():
    from vlndist.models.avast import AVASTConfig

    for bad in (dict(memory="yes"), dict(memory_dim=0), dict(memory_slots=-1)):
        with pytest.raises(ValueError, match=next(iter(bad))):
            AVASTConfig(**bad)
    assert C and V


@pytest.mark.slow
def test_a_memory_policy_trains_serves_and_acts_from_python(tmp_path):
    """The whole path with memory on: rollouts and re-evaluated replay (BC, then DAgger), evaluation, the
    saved policy, the Python agent on the Gymnasium env walking the server's greedy path."""
    import asyncio

    import numpy as np

    from learner.config import load_config
    from learner.local import train
    from vlndist.agent import Agent
    from vlndist.serve.engine import Engine
    from vlndist.serve.loading import resolve_policy
    from vlndist.serve.schemas import NavigateRequest, parse

    cfg = load_config("synthetic_ast_dagger", [
        "model_config={tracker: ast, hidden: 32, word_dim: 16, attn_dim: 16, cand_dim: 16, pose_dim: 16, "
        "head_hidden: 16, memory: true, memory_dim: 16, memory_slots: 8}", "envs=4", "batch_episodes=4",
        "phases=[{algo: bc, updates: 2}, {algo: dagger, updates: 2}]", "eval_every=4", "eval_splits=[val_seen]",
        "time_budget_s=0"])
    run = tmp_path / "run"
    train(cfg, run, quiet=True)
    agent = Agent.load(run)
    assert agent.policy.config.memory
    env = agent.make_env(split="val_seen")
    src = resolve_policy(str(run))
    engine = Engine.load(src.policy_dir, src.data_dir)

    async def decide(d):
        return engine.decide([d])[0]

    obs, _ = env.reset(seed=0)
    ep = env.unwrapped.env.episodes[int(env.unwrapped.batch_observation["episode"][0])]
    done, info = False, {}
    while not done:
        obs, _, terminated, truncated, info = env.step(int(np.argmax(agent.probabilities(env))))
        done = terminated or truncated
    req = parse(NavigateRequest, {"scan": ep.scan, "viewpoint": ep.start, "heading": ep.heading,
                                  "instruction": ep.instruction})
    assert info["trajectory"] == asyncio.run(engine.navigate(req, decide))["trajectory"]
