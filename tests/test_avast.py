"""AST / AVAST (vlndist.models.avast): masks, padding, the VRNN terms, keyed noise, evaluate == act,
gradients and persistence, on tiny random inputs; and re-evaluation of episodes rolled out on the
synthetic world."""

from __future__ import annotations

import math
from dataclasses import fields

import numpy as np
import pytest
import torch
from torch import nn

from vlndist.data import DataDir
from vlndist.data.features import FeatureStore
from vlndist.data.tokenizer import Vocabulary
from vlndist.env.batch import BatchEnv
from vlndist.env.config import EnvConfig
from vlndist.models import InputBuilder, stack_observations
from vlndist.models.avast import (AVAST, AVASTConfig, TiledLinear, gaussian_kl, gaussian_logp, keyed_normal,
                                  tile_angle)
from vlndist.models import load_policy
from vlndist.models.inputs import StepInputs

B, C, N, D, L = 3, 5, 6, 16, 7
WORDS = [f"w{i}" for i in range(20)]
VOCAB = Vocabulary(WORDS)
V = len(VOCAB)
TRACKERS = ("ast", "avast")
REGISTRY = {"avast": (AVAST, AVASTConfig)}
SMALL = dict(word_dim=8, hidden=16, latent=6, angle_dim=16, pose_dim=8, attn_dim=8, cand_dim=8, head_hidden=8)


def make_model(tracker="avast", seed=0, **kw) -> AVAST:
    torch.manual_seed(seed)
    return AVAST(AVASTConfig(tracker=tracker, **{**SMALL, **kw}), V, D)


def make_inputs(lead=(B,), seed=1, episode0=100) -> StepInputs:
    """Random inputs: STOP at slot 0 (valid in even rows), slot 1 always a valid move, the rest random."""
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*lead, *s, generator=g)  # noqa: E731
    mask = torch.rand(*lead, C, generator=g) < 0.6
    mask[..., 1] = True
    stop = torch.zeros(*lead, C, dtype=torch.bool)
    stop[..., 0] = True
    rows = torch.arange(lead[0]).view(-1, *([1] * (len(lead) - 1))).expand(lead)
    mask[..., 0] = rows % 2 == 0
    stop &= mask
    cand_feat = r(C, D).masked_fill(~mask[..., None] | stop[..., None], 0.0)
    episode = (episode0 + rows).long()
    step = torch.zeros(lead, dtype=torch.long) if len(lead) == 1 else torch.arange(lead[1]).expand(lead)
    d = dict(pano=r(36, D), view_angle=r(36, 4), cand_feat=cand_feat, cand_angle=r(C, 4), cand_mask=mask,
             stop_mask=stop, cand_node=torch.zeros(*lead, C, dtype=torch.long), node_feat=r(N, D),
             node_angle=r(N, 4), tree_parent=torch.zeros(*lead, N, dtype=torch.long),
             tree_depth=torch.zeros(*lead, N, dtype=torch.long), node_mask=torch.ones(*lead, N, dtype=torch.bool),
             pointer=torch.zeros(lead, dtype=torch.long), pose=r(4), key=torch.stack([episode, step], dim=-1))
    for f in fields(StepInputs):  # fields this model does not read (e.g. the history of other models)
        if f.name not in d:
            is_mask = f.name.endswith("mask")
            d[f.name] = torch.ones(*lead, N, dtype=torch.bool) if is_mask else torch.zeros(*lead, N, dtype=torch.long)
    return StepInputs(**d)


def make_tokens(seed=2, pad_with=0, extra_pad=0):
    """(B, L + extra_pad) tokens: the same words up to each length, then 0 or random junk."""
    g = torch.Generator().manual_seed(seed)
    lengths = torch.tensor([L, 3, 5])
    words = torch.randint(1, V, (B, L), generator=g)
    tokens = torch.cat([words, torch.zeros(B, extra_pad, dtype=torch.long)], dim=1)
    beyond = torch.arange(L + extra_pad) >= lengths[:, None]
    fill = torch.randint(1, V, tokens.shape) if pad_with == "junk" else torch.zeros_like(tokens)
    return torch.where(beyond, fill, tokens), lengths


def outputs_close(a, b, atol=1e-5):
    assert torch.equal(torch.isinf(a.logits), torch.isinf(b.logits))
    fin = torch.isfinite(a.logits)
    torch.testing.assert_close(a.logits[fin], b.logits[fin], atol=atol, rtol=0)
    for k in ("value", "q1", "q2"):
        torch.testing.assert_close(getattr(a, k), getattr(b, k), atol=atol, rtol=0)
    assert a.aux.keys() == b.aux.keys()
    for k in a.aux:
        torch.testing.assert_close(a.aux[k], b.aux[k], atol=atol, rtol=0)
    for x, y in zip(a.state, b.state):
        torch.testing.assert_close(x, y, atol=atol, rtol=0)


# --- config ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("field,value", [("tracker", "gru"), ("hidden", 0), ("latent", 2.5), ("angle_dim", 130),
                                         ("dropout", 1.0), ("feature_dropout", -0.1), ("elbo_weight", -1.0),
                                         ("kl_weight", float("nan")), ("noise_seed", -1), ("word_dim", True)])
def test_config_rejects_bad_values_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        AVASTConfig(**{field: value})


def test_config_is_frozen_and_defaults_are_valid():
    cfg = AVASTConfig()
    assert cfg.tracker == "avast" and cfg.angle_reps == 32
    with pytest.raises(AttributeError):
        cfg.hidden = 3  # type: ignore[misc]


# --- the step --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("tracker", TRACKERS)
@pytest.mark.parametrize("train", [True, False])
def test_logits_are_minus_inf_exactly_where_masked(tracker, train):
    model = make_model(tracker).train(train)
    x = make_inputs()
    lang = model.encode_language(*make_tokens())
    out = model.act(lang, None, x)
    assert out.logits.shape == out.q1.shape == out.q2.shape == (B, C) and out.value.shape == (B,)
    assert torch.equal(torch.isneginf(out.logits), ~x.cand_mask)
    assert torch.isfinite(out.logits[x.cand_mask]).all()
    for t in (out.value, out.q1, out.q2, out.aux["kl"], out.aux["recon_logp"]):
        assert torch.isfinite(t).all()
    assert out.aux["kl"].shape == (B,) and out.aux["recon_logp"].shape == (B, C)
    assert torch.equal(out.aux["recon_mask"], (x.cand_mask & ~x.stop_mask) if tracker == "avast"
                       else torch.zeros_like(x.cand_mask))
    if tracker == "ast":
        assert not out.aux["kl"].any() and not out.aux["recon_logp"].any()
    else:
        assert (out.aux["kl"] >= 0).all()
    assert out.state[0].shape == out.state[1].shape == (B, SMALL["hidden"])


@pytest.mark.parametrize("tracker", TRACKERS)
@pytest.mark.parametrize("train", [True, False])
def test_padding_beyond_lengths_changes_nothing(tracker, train):
    model = make_model(tracker).train(train)
    x = make_inputs()
    ref_lang = model.encode_language(*make_tokens())
    ref = model.act(ref_lang, None, x)
    for pad_with, extra in (("junk", 0), ("junk", 4), (0, 3)):
        lang = model.encode_language(*make_tokens(pad_with=pad_with, extra_pad=extra))
        torch.testing.assert_close(lang.summary, ref_lang.summary, atol=1e-6, rtol=0)
        torch.testing.assert_close(lang.tokens[:, :L], ref_lang.tokens, atol=1e-6, rtol=0)
        assert not lang.tokens[~lang.mask].any()
        outputs_close(model.act(lang, None, x), ref, atol=1e-6)


def test_encoder_rejects_bad_lengths():
    model = make_model()
    tokens, _ = make_tokens()
    with pytest.raises(ValueError, match="lengths"):
        model.encode_language(tokens, torch.tensor([0, 3, 5]))
    with pytest.raises(ValueError, match="lengths"):
        model.encode_language(tokens, torch.tensor([L + 1, 3, 5]))


def test_initial_state_is_eq1_and_the_encoder_cell():
    model = make_model()
    lang = model.encode_language(*make_tokens())
    h0, c0 = model.initial_state(lang)
    torch.testing.assert_close(h0, torch.tanh(model.g_tau0(lang.summary)))
    _, (_, c_n) = model.f_u(model.embed(make_tokens()[0][:1]))  # row 0 has no padding
    torch.testing.assert_close(c0[:1], c_n[-1], atol=1e-6, rtol=0)


# --- the VRNN terms and the folded layers ---------------------------------------------------------------

def test_kl_is_zero_when_posterior_equals_prior_and_is_kl_q_p():
    g = torch.Generator().manual_seed(0)
    mu, lv = torch.randn(4, 6, generator=g), torch.randn(4, 6, generator=g)
    assert torch.allclose(gaussian_kl(mu, lv, mu, lv), torch.zeros(4), atol=1e-6)
    mu_p, lv_p = torch.randn(4, 6, generator=g), torch.randn(4, 6, generator=g)
    kl = gaussian_kl(mu, lv, mu_p, lv_p)
    q = torch.distributions.Normal(mu, (0.5 * lv).exp())
    p = torch.distributions.Normal(mu_p, (0.5 * lv_p).exp())
    torch.testing.assert_close(kl, torch.distributions.kl_divergence(q, p).sum(-1))  # KL(q || p)
    assert (kl > 0).all()
    assert not torch.allclose(kl, torch.distributions.kl_divergence(p, q).sum(-1))


def test_gaussian_logp_matches_torch():
    g = torch.Generator().manual_seed(0)
    x, mu, lv = (torch.randn(3, 5, generator=g) for _ in range(3))
    ref = torch.distributions.Normal(mu, (0.5 * lv).exp()).log_prob(x).sum(-1)
    torch.testing.assert_close(gaussian_logp(x, mu, lv), ref)


def test_tiled_linear_equals_the_literal_layer():
    torch.manual_seed(0)
    layer = TiledLinear(D, 16, 7)
    feat, angle = torch.randn(3, 2, D), torch.randn(3, 2, 4)
    literal = torch.cat([feat, tile_angle(angle, 4)], dim=-1)
    assert torch.equal(literal[..., D + 4:D + 8], angle)
    w = torch.cat([layer.feat.weight, layer.angle.weight], dim=1)
    torch.testing.assert_close(layer(feat, angle), nn.functional.linear(literal, w, layer.feat.bias))
    pose = TiledLinear(0, 16, 5)
    torch.testing.assert_close(pose(None, angle), pose.angle(tile_angle(angle, 4)))


def test_view_attention_equals_eq2_literally():
    model = make_model()
    x = make_inputs()
    h = torch.randn(B, SMALL["hidden"])
    ev_feat, ev_angle = model.attend_views(h, x.pano, x.view_angle)
    views = torch.cat([x.pano, tile_angle(x.view_angle, 4)], dim=-1)  # V_t (B, 36, D + 16)
    w_k = torch.cat([model.view_key.feat.weight, model.view_key.angle.weight], dim=1)
    q, k = model.view_query(h), views @ w_k.T
    alpha = torch.softmax((k @ q[..., None]).squeeze(-1) / math.sqrt(SMALL["attn_dim"]), dim=-1)
    e_v = (alpha[:, None] @ views).squeeze(1)
    torch.testing.assert_close(torch.cat([ev_feat, tile_angle(ev_angle, 4)], dim=-1), e_v, atol=1e-5, rtol=1e-5)


def test_intention_logp_equals_the_literal_gaussian():
    model = make_model()
    x = make_inputs()
    s, h = torch.randn(B, SMALL["latent"]), torch.randn(B, SMALL["hidden"])
    logp, mask = model.intention_logp(s, h, x)
    mu, lv = model.decoder(torch.cat([s, h], dim=-1)).chunk(2, dim=-1)
    lv = 6.0 * torch.tanh(lv / 6.0)
    target = torch.cat([x.cand_feat, tile_angle(x.cand_angle, 4)], dim=-1)  # each candidate's view
    ref = gaussian_logp(target, mu[:, None], lv[:, None]).masked_fill(~mask, 0.0)
    torch.testing.assert_close(logp, ref, atol=1e-4, rtol=1e-6)
    assert torch.equal(mask, x.cand_mask & ~x.stop_mask)


# --- keyed noise ----------------------------------------------------------------------------------------

def test_keyed_noise_same_key_same_noise_other_key_other_noise():
    key = torch.tensor([[7, 0], [7, 1], [8, 0], [7, 0], [-3, 2], [2**40 + 7, 0]])
    z = keyed_normal(key, 5)
    assert z.shape == (6, 5) and z.dtype == torch.float32
    assert torch.equal(z[0], z[3])  # same key
    assert torch.equal(keyed_normal(key, 5), z)  # every call
    for i, j in [(0, 1), (0, 2), (1, 2), (0, 4), (0, 5)]:
        assert not torch.allclose(z[i], z[j])
    assert not torch.allclose(keyed_normal(key, 5, seed=1), z)
    torch.testing.assert_close(keyed_normal(key.view(2, 3, 2), 5), z.view(2, 3, 5))  # any leading shape
    assert torch.equal(keyed_normal(key, 6)[:, :3], keyed_normal(key, 5)[:, :3])
    # extra key columns (e.g. a rollout id) are hashed too
    wide = torch.cat([key, torch.tensor([[0], [0], [0], [1], [0], [0]])], dim=1)
    zw = keyed_normal(wide, 5)
    assert torch.equal(zw[0], keyed_normal(wide[:1], 5)[0]) and not torch.allclose(zw[0], zw[3])


def test_keyed_noise_is_standard_normal():
    ep = torch.arange(4000)
    key = torch.stack([ep.repeat_interleave(5), torch.arange(5).repeat(4000)], dim=-1)  # neighbouring keys
    z = keyed_normal(key, 8)
    assert abs(z.mean()) < 0.02 and abs(z.std() - 1) < 0.02
    corr = torch.corrcoef(z.T)
    assert (corr - torch.eye(8)).abs().max() < 0.03
    step_corr = torch.corrcoef(torch.stack([z.view(4000, 5, 8)[:, 0].flatten(), z.view(4000, 5, 8)[:, 1].flatten()]))
    assert abs(step_corr[0, 1]) < 0.03


def test_model_noise_follows_the_key():
    model = make_model().train()
    lang = model.encode_language(*make_tokens())
    x = make_inputs()
    a, b = model.act(lang, None, x), model.act(lang, None, x)
    outputs_close(a, b, atol=0)
    other = model.act(lang, None, make_inputs(episode0=555))  # same tensors but the key
    assert not torch.allclose(other.value, a.value)
    mean = model.eval().act(lang, None, x)  # the posterior mean
    assert not torch.allclose(mean.value, a.value)
    outputs_close(mean, model.act(lang, None, make_inputs(episode0=555)), atol=0)  # eval: no noise at all


# --- evaluate == act, gradients, the ELBO ---------------------------------------------------------------

@pytest.mark.parametrize("tracker", TRACKERS)
@pytest.mark.parametrize("train", [True, False])
def test_evaluate_equals_acting_step_by_step(tracker, train):
    T = 4
    model = make_model(tracker).train(train)
    lang = model.encode_language(*make_tokens())
    xs = make_inputs((B, T))
    valid = torch.ones(B, T, dtype=torch.bool)
    with torch.no_grad():
        ev = model.evaluate(lang, xs, valid)
        state, steps = None, []
        for t in range(T):
            steps.append(model.act(lang, state, xs.select((slice(None), t))))
            state = steps[-1].state
    assert ev.logits.shape == (B, T, C) and ev.aux["kl"].shape == (B, T)
    for t, out in enumerate(steps):
        sliced = type(ev)(ev.logits[:, t], ev.value[:, t], ev.q1[:, t], ev.q2[:, t], out.state,
                          {k: v[:, t] for k, v in ev.aux.items()})
        outputs_close(sliced, out)
    for x, y in zip(ev.state, state):
        torch.testing.assert_close(x, y, atol=1e-5, rtol=0)


@pytest.mark.parametrize("tracker", TRACKERS)
def test_every_parameter_gets_a_gradient(tracker):
    T = 3
    model = make_model(tracker).train()
    lang = model.encode_language(*make_tokens())
    xs = make_inputs((B, T))
    valid = torch.ones(B, T, dtype=torch.bool)
    valid[2, 2] = False
    out = model.evaluate(lang, xs, valid)
    # a taken action per step: a valid move in most rows, STOP where row 0 may stop
    actions = torch.ones(B, T, dtype=torch.long)
    actions[0, 1] = 0
    m = xs.cand_mask & valid[..., None]
    loss = (out.logits.masked_fill(~m, 0.0).sum() + out.value.sum() + out.q1.sum() + out.q2.sum()
            + elbo_loss(model, out, actions, valid))
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing, missing


def elbo_loss(model, out, actions, valid):
    """The AVAST ELBO as the learner composes it: the model's per-step terms, vlndist.algos.elbo_loss."""
    from vlndist.algos import ELBOConfig, elbo_loss as loss

    terms = model.elbo_terms(out, actions, valid)
    cfg = ELBOConfig(weight=model.config.elbo_weight / model.observation_size, kl_weight=model.config.kl_weight)
    return loss(terms["kl"], terms["recon"], valid, cfg)


def test_elbo_terms_pick_the_taken_action():
    T = 3
    model = make_model().train()
    lang = model.encode_language(*make_tokens())
    xs = make_inputs((B, T))
    valid = torch.ones(B, T, dtype=torch.bool)
    valid[1, 2] = False
    actions = torch.ones(B, T, dtype=torch.long)
    actions[0, 0] = 0  # STOP (row 0 may stop)
    out = model.evaluate(lang, xs, valid)
    terms = model.elbo_terms(out, actions, valid)
    rl, kl = out.aux["recon_logp"], out.aux["kl"]
    assert terms["recon"][0, 0] == 0 and terms["kl"][0, 0] == kl[0, 0]  # STOP: the KL term only
    assert terms["recon"][0, 1] == rl[0, 1, 1] and terms["recon"][2, 2] == rl[2, 2, 1]
    assert terms["elbo"][1, 2] == 0 and terms["kl"][1, 2] == 0  # not a valid step
    torch.testing.assert_close(terms["elbo"], terms["recon"] - terms["kl"])
    loss = elbo_loss(model, out, actions, valid)
    torch.testing.assert_close(loss, -terms["elbo"].sum() / (valid.sum() * (D + SMALL["angle_dim"])))
    ast = make_model("ast")
    ast_out = ast.evaluate(ast.encode_language(*make_tokens()), xs, valid)
    assert not ast.elbo_terms(ast_out, actions, valid)["elbo"].any()


# --- persistence -----------------------------------------------------------------------------------------

@pytest.mark.parametrize("tracker", TRACKERS)
def test_save_then_load_gives_identical_outputs(tmp_path, tracker):
    model = make_model(tracker, noise_seed=9, elbo_weight=0.5).train()
    model.save(tmp_path / "policy", VOCAB)
    loaded, vocab, meta = load_policy(tmp_path / "policy", registry=REGISTRY)
    assert isinstance(loaded, AVAST) and loaded.config == model.config and vocab.itos == VOCAB.itos
    assert meta["model"] == "avast" and loaded.feature_dim == D
    loaded.train()
    xs = make_inputs((B, 2))
    valid = torch.ones(B, 2, dtype=torch.bool)
    with torch.no_grad():
        a = model.evaluate(model.encode_language(*make_tokens()), xs, valid)
        b = loaded.evaluate(loaded.encode_language(*make_tokens()), xs, valid)
        outputs_close(a, b, atol=0)
        model.eval()
        loaded.eval()
        outputs_close(model.act(model.encode_language(*make_tokens()), None, make_inputs()),
                      loaded.act(loaded.encode_language(*make_tokens()), None, make_inputs()), atol=0)


def test_registered_in_the_model_registry(tmp_path):
    model = make_model("ast")
    model.save(tmp_path / "p", VOCAB)
    loaded, _, _ = load_policy(tmp_path / "p")  # vlndist.models.MODELS
    assert isinstance(loaded, AVAST) and loaded.config == model.config


@pytest.mark.parametrize("tracker", TRACKERS)
def test_reevaluating_env_episodes_matches_acting(default_world, tracker):
    """Rollouts on the synthetic world through InputBuilder (keys from the env's episode and step), then
    the stored episodes re-evaluated in one call: the same noise, the same outputs."""
    data = DataDir(default_world[0])
    vocab = Vocabulary.build(e.instruction for e in data.episodes("train"))
    env = BatchEnv(data, "val_unseen", 4, EnvConfig(action_space="panoramic", candidate_order="avast"), vocab=vocab,
                   autoreset=False)
    features = FeatureStore.open(data.root, "objects")
    build = InputBuilder(env.world, features)
    torch.manual_seed(0)
    m = AVAST(AVASTConfig(tracker=tracker, **SMALL), len(vocab), features.dim).train()
    obs = env.reset(seed=0)
    tokens = torch.from_numpy(obs["instruction"]).long()
    lang = m.encode_language(tokens, (tokens != 0).sum(1))
    rng = np.random.default_rng(0)
    steps, acted, valid, state = [], [], [], None
    live = np.ones(4, dtype=bool)
    for _ in range(6):
        steps.append(obs)
        with torch.no_grad():
            out = m.act(lang, state, build(obs))
            lean = m.act(lang, state, build(obs), only_logits=True)  # what acting uses: the same numbers
        assert torch.equal(lean.logits, out.logits) and all(torch.equal(a, b) for a, b in zip(lean.state, out.state))
        assert lean.value is None and lean.q1 is None and lean.q2 is None and lean.aux == {}
        acted.append(out)
        state = out.state
        valid.append(live.copy())
        a = np.where(live, (rng.random(4) * obs["num_candidates"]).astype(np.int64), obs["stop_index"])
        obs, _, done, _ = env.step(a)
        live &= ~done
    stored = build(stack_observations(steps))
    with torch.no_grad():
        ev = m.evaluate(lang, stored, torch.from_numpy(np.stack(valid, 1)))
    for t, out in enumerate(acted):
        ok = torch.from_numpy(valid[t])
        assert torch.equal(torch.isinf(ev.logits[:, t][ok]), torch.isinf(out.logits[ok]))
        fin = torch.isfinite(out.logits[ok])
        torch.testing.assert_close(ev.logits[:, t][ok][fin], out.logits[ok][fin], atol=1e-5, rtol=0)
        torch.testing.assert_close(ev.aux["kl"][:, t][ok], out.aux["kl"][ok], atol=1e-5, rtol=0)
