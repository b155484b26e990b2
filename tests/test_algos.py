"""The training losses of vlndist.algos against values worked out by hand on tiny inputs.

Logits are chosen as logs of small weights so that the softmax is exact: ``[0, ln 2, 0]`` gives
pi = [1/4, 1/2, 1/4] and ``[ln 3, 0, -inf]`` (last candidate masked) gives pi = [3/4, 1/4, 0].
Constants used below: ln 2 = 0.693147, ln 3 = 1.098612, ln 0.75 = -0.287682, ln 0.25 = -1.386294.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from vlndist.algos import (BCConfig, DAggerConfig, ELBOConfig, REINFORCEConfig, SACDiscreteConfig, bc_loss, beta_at,
                           dagger_loss, discounted_returns, elbo_loss, init_log_alpha, masked_entropy,
                           masked_log_softmax, masked_softmax, mix_actions, reinforce_loss, sac_discrete_loss,
                           soft_state_value, soft_update, target_entropy, td_targets)
from vlndist.algos.sac_discrete import demo_margin_loss

INF = float("-inf")
LN2, LN3 = math.log(2.0), math.log(3.0)
approx = lambda x, tol=1e-5: pytest.approx(x, abs=tol)  # noqa: E731


def close(t: torch.Tensor, expected, tol=1e-5):
    assert torch.allclose(t.detach().double(), torch.tensor(expected, dtype=torch.float64), atol=tol), (t, expected)


def episode():
    """One episode, T = 3 with 2 valid steps + 1 padding step, C = 3.

    step 0: all 3 candidates valid, logits [0, ln 2, 0] -> pi = [.25, .5, .25], action 1
    step 1: candidate 2 masked,     logits [ln 3, 0, -inf] -> pi = [.75, .25, 0], action 0
    step 2: padding, every candidate masked (logits all -inf)."""
    logits = torch.tensor([[[0.0, LN2, 0.0], [LN3, 0.0, INF], [INF, INF, INF]]], requires_grad=True)
    mask = torch.tensor([[[True, True, True], [True, True, False], [False, False, False]]])
    actions = torch.tensor([[1, 0, 0]])
    valid = torch.tensor([[True, True, False]])
    return logits, mask, actions, valid


# --- masked_log_softmax --------------------------------------------------------------------------------

def test_masked_log_softmax_zero_at_masked_and_on_padding_rows():
    logits, mask, _, _ = episode()
    logp = masked_log_softmax(logits, mask)
    close(logp, [[[math.log(.25), math.log(.5), math.log(.25)], [math.log(.75), math.log(.25), 0.0], [0, 0, 0]]])
    close(masked_softmax(logits, mask), [[[.25, .5, .25], [.75, .25, 0], [0, 0, 0]]])
    # entropies: step 0 -(2 * .25 ln .25 + .5 ln .5) = 1.5 ln 2 = 1.039721; step 1 -(.75 ln .75 + .25 ln .25)
    # = .215762 + .346574 = .562335; padding 0
    close(masked_entropy(logits, mask), [[1.039721, 0.562335, 0.0]])


def test_masked_entries_get_no_gradient_even_if_nan():
    logits = torch.tensor([[1.0, float("nan"), 2.0], [float("nan"), INF, 5.0], [INF, INF, INF]], requires_grad=True)
    mask = torch.tensor([[True, False, True], [False, False, False], [False, False, False]])
    logp = masked_log_softmax(logits, mask)
    assert torch.isfinite(logp).all()
    (logp * torch.arange(1.0, 4.0)).sum().backward()
    assert torch.isfinite(logits.grad).all()
    assert (logits.grad[~mask] == 0).all()
    assert (logp[1:] == 0).all()


# --- behaviour cloning -----------------------------------------------------------------------------------

def test_bc_cross_entropy_and_gradient():
    logits, mask, actions, valid = episode()
    out = bc_loss(logits, mask, actions, valid)
    # CE: step 0 -ln .5 = .693147, step 1 -ln .75 = .287682; mean over the 2 valid steps = .490415
    assert out["loss"].item() == approx(0.490415)
    assert out["accuracy"].item() == approx(1.0)  # argmax is the teacher's action at both steps
    out["loss"].backward()
    # dCE/dz = (pi - onehot) / N: step 0 ([.25, .5, .25] - [0, 1, 0]) / 2; step 1 ([.75, .25, 0] - [1, 0, 0]) / 2
    close(logits.grad, [[[0.125, -0.25, 0.125], [-0.125, 0.125, 0.0], [0, 0, 0]]])


def test_bc_label_smoothing_over_valid_candidates_only():
    logits, mask, actions, valid = episode()
    out = bc_loss(logits, mask, actions, valid, BCConfig(label_smoothing=0.1))
    # step 0 (K = 3): .9 * ln 2 + .1 * (ln 4 + ln 2 + ln 4) / 3 = .623832 + .1 * 1.155245 = .739357
    # step 1 (K = 2, the masked candidate takes no mass): .9 * .287682 + .1 * (.287682 + 1.386294) / 2 = .342613
    # mean = (.739357 + .342613) / 2 = .540985
    assert out["loss"].item() == approx(0.540985)


def test_bc_rejects_a_label_at_a_masked_candidate():
    logits, mask, _, valid = episode()
    with pytest.raises(ValueError, match="not a valid candidate"):
        bc_loss(logits, mask, torch.tensor([[1, 2, 0]]), valid)  # step 1's candidate 2 is masked
    bc_loss(logits, mask, torch.tensor([[1, 0, 2]]), valid)  # a padding step's label is not checked


# --- DAgger ----------------------------------------------------------------------------------------------

def test_beta_schedules():
    lin = DAggerConfig(beta0=1.0, beta_min=0.1, schedule="linear", decay_iterations=4)
    # 1 - 0.9 * i / 4: 1, .775, .55, .325, .1, then the floor .1
    assert [lin.beta_at(i) for i in range(6)] == pytest.approx([1.0, 0.775, 0.55, 0.325, 0.1, 0.1])
    exp = DAggerConfig(beta0=1.0, beta_min=0.05, schedule="exponential", decay=0.5)
    # .5 ** i: 1, .5, .25, .125, .0625, then .03125 < .05 -> .05
    assert [exp.beta_at(i) for i in range(6)] == pytest.approx([1.0, 0.5, 0.25, 0.125, 0.0625, 0.05])
    assert beta_at(2, DAggerConfig(beta0=0.8, decay=0.5)) == pytest.approx(0.2)
    with pytest.raises(ValueError, match="iteration"):
        lin.beta_at(-1)


def test_mix_actions_beta_0_and_1_numpy_and_torch():
    teacher, student = np.array([[1, 2, 3], [4, 5, 6]]), np.array([[7, 8, 9], [0, 1, 2]])
    for rng in (np.random.default_rng(0), 3, None, torch.Generator().manual_seed(0)):
        np.testing.assert_array_equal(mix_actions(teacher, student, 1.0, rng), teacher)
        np.testing.assert_array_equal(mix_actions(teacher, student, 0.0, rng), student)
    t, s = torch.from_numpy(teacher), torch.from_numpy(student)
    for rng in (torch.Generator().manual_seed(1), np.random.default_rng(1)):
        out = mix_actions(t, s, 1.0, rng)
        assert isinstance(out, torch.Tensor) and out.dtype == t.dtype and torch.equal(out, t)
        assert torch.equal(mix_actions(t, s, 0.0, rng), s)


def test_mix_actions_picks_the_teacher_with_probability_beta():
    teacher, student = np.ones(20000, dtype=np.int64), np.zeros(20000, dtype=np.int64)
    frac = mix_actions(teacher, student, 0.3, np.random.default_rng(0)).mean()
    assert frac == pytest.approx(0.3, abs=0.015)
    a = mix_actions(teacher, student, 0.3, np.random.default_rng(5))
    b = mix_actions(teacher, student, 0.3, np.random.default_rng(5))
    np.testing.assert_array_equal(a, b)  # seeded: reproducible
    with pytest.raises(ValueError, match="beta"):
        mix_actions(teacher, student, 1.5, 0)
    with pytest.raises(ValueError, match="shape"):
        mix_actions(teacher, student[:3], 0.5, 0)


def test_dagger_loss_uses_the_oracle_labels():
    logits, mask, _, valid = episode()
    oracle = torch.tensor([[0, 1, 0]])  # the executed actions may differ; the labels are the oracle's
    out = dagger_loss(logits, mask, oracle, valid)
    # -ln .25 = 1.386294 and -ln .25 = 1.386294: mean 1.386294; neither is the argmax
    assert out["loss"].item() == approx(1.386294)
    assert out["accuracy"].item() == approx(0.0)


# --- REINFORCE -------------------------------------------------------------------------------------------

def test_discounted_returns():
    rewards = torch.tensor([[1.0, 0.0, 2.0, 5.0], [3.0, 7.0, 7.0, 7.0]])
    valid = torch.tensor([[True, True, True, False], [True, False, False, False]])
    # row 0, gamma .9: G2 = 2, G1 = 0 + .9 * 2 = 1.8, G0 = 1 + .9 * 1.8 = 2.62; the padding reward 5 is ignored
    # row 1: one step, G0 = 3
    close(discounted_returns(rewards, valid, 0.9), [[2.62, 1.8, 2.0, 0.0], [3.0, 0.0, 0.0, 0.0]])


def reinforce_inputs():
    logits, mask, actions, valid = episode()
    rewards = torch.tensor([[1.0, 2.0, 99.0]])
    values = torch.tensor([[0.5, 1.5, 7.0]], requires_grad=True)
    return logits, mask, values, actions, rewards, valid


def test_reinforce_loss_values():
    logits, mask, values, actions, rewards, valid = reinforce_inputs()
    out = reinforce_loss(logits, mask, values, actions, rewards, valid,
                         REINFORCEConfig(gamma=0.5, vf_coef=0.5, ent_coef=0.01))
    # G1 = 2, G0 = 1 + .5 * 2 = 2; A0 = 2 - .5 = 1.5, A1 = 2 - 1.5 = .5
    # policy = -(1.5 ln .5 + .5 ln .75) / 2 = (1.039721 + .143841) / 2 = .591781
    # value  = .5 * ((.5 - 2)^2 + (1.5 - 2)^2) / 2 = .5 * 2.5 / 2 = .625
    # entropy = (1.039721 + .562335) / 2 = .801028
    # total = .591781 + .5 * .625 - .01 * .801028 = .896271
    assert out["policy"].item() == approx(0.591781)
    assert out["value"].item() == approx(0.625)
    assert out["entropy"].item() == approx(0.801028)
    assert out["loss"].item() == approx(0.896271)
    assert out["mean_ratio"].item() == approx(1.0) and out["clipped_fraction"].item() == approx(0.0)
    assert out["mean_return"].item() == approx(2.0) and out["mean_advantage"].item() == approx(1.0)


def test_reinforce_gradients():
    logits, mask, values, actions, rewards, valid = reinforce_inputs()
    out = reinforce_loss(logits, mask, values, actions, rewards, valid,
                         REINFORCEConfig(gamma=0.5, vf_coef=0.5, ent_coef=0.0))
    out["loss"].backward()
    # d loss / d z_{t,c} = -A_t (onehot - pi) / N, N = 2:
    # step 0: -1.5 * ([0, 1, 0] - [.25, .5, .25]) / 2 = [.1875, -.375, .1875]
    # step 1: -0.5 * ([1, 0, 0] - [.75, .25, 0]) / 2 = [-.0625, .0625, 0]; padding: 0
    close(logits.grad, [[[0.1875, -0.375, 0.1875], [-0.0625, 0.0625, 0.0], [0.0, 0.0, 0.0]]])
    # the baseline gets gradient only from the value loss: vf_coef (V - G) / N = .5 * [-1.5, -.5] / 2
    close(values.grad, [[-0.375, -0.125, 0.0]])


def test_reinforce_entropy_gradient():
    logits, mask, _, actions, rewards, valid = reinforce_inputs()
    values = torch.tensor([[2.0, 2.0, 0.0]])  # = the returns: A = 0, so only the entropy term has gradient
    out = reinforce_loss(logits, mask, values, actions, rewards, valid,
                         REINFORCEConfig(gamma=0.5, vf_coef=0.0, ent_coef=1.0))
    out["loss"].backward()
    # d(-H)/dz_c = pi_c (ln pi_c + H), divided by N = 2:
    # step 0 (H = 1.039721): .25 (-1.386294 + 1.039721) / 2 = -.043322, .5 (-.693147 + 1.039721) / 2 = .086643
    # step 1 (H = .562335): .75 (-.287682 + .562335) / 2 = .102995, .25 (-1.386294 + .562335) / 2 = -.102995;
    # the masked candidate and the padding step: 0
    close(logits.grad, [[[-0.043322, 0.086643, -0.043322], [0.102995, -0.102995, 0.0], [0.0, 0.0, 0.0]]])


def test_reinforce_truncated_importance_ratio():
    logits, mask, values, actions, rewards, valid = reinforce_inputs()
    # mu(a_0) = .25 -> pi / mu = .5 / .25 = 2 -> truncated to rho_bar = 1; mu(a_1) = 1 -> .75 / 1 = .75
    # the padding step's -inf behaviour log-prob must not leak
    behaviour = torch.tensor([[math.log(0.25), 0.0, INF]])
    out = reinforce_loss(logits, mask, values, actions, rewards, valid,
                         REINFORCEConfig(gamma=0.5, vf_coef=0.0, ent_coef=0.0, rho_bar=1.0), behaviour_logp=behaviour)
    assert out["mean_ratio"].item() == approx(1.375)    # (2 + .75) / 2
    assert out["mean_rho"].item() == approx(0.875)      # (1 + .75) / 2
    assert out["clipped_fraction"].item() == approx(0.5)
    # policy = -(1 * 1.5 ln .5 + .75 * .5 ln .75) / 2 = (1.039721 + .107881) / 2 = .573801
    assert out["policy"].item() == approx(0.573801)
    out["loss"].backward()
    # rho is a constant: step 0 as before (rho 1), step 1 scaled by .75: .75 * [-.0625, .0625, 0]
    close(logits.grad, [[[0.1875, -0.375, 0.1875], [-0.046875, 0.046875, 0.0], [0.0, 0.0, 0.0]]])
    assert torch.isfinite(logits.grad).all()


def test_reinforce_advantage_normalisation():
    logits, mask, values, actions, rewards, valid = reinforce_inputs()
    out = reinforce_loss(logits, mask, values, actions, rewards, valid,
                         REINFORCEConfig(gamma=0.5, ent_coef=0.0, normalize_advantages=True))
    # A = [1.5, .5]: mean 1, std .5 -> [1, -1]; policy = -(ln .5 - ln .75) / 2 = (.693147 - .287682) / 2
    assert out["policy"].item() == approx(0.202733)


# --- SAC-discrete ----------------------------------------------------------------------------------------

def test_soft_state_value_ignores_masked_candidates():
    logits = torch.tensor([0.0, 0.0, INF])
    mask = torch.tensor([True, True, False])
    q1, q2 = torch.tensor([1.0, 3.0, 5.0]), torch.tensor([2.0, 2.0, 5.0])  # 5 at the masked one is ignored
    # pi = [.5, .5]; min Q = [1, 2]; alpha = .5:
    # V = .5 (1 - .5 ln .5) + .5 (2 - .5 ln .5) = 1.5 + .5 ln 2 = 1.846574
    assert soft_state_value(logits, mask, q1, q2, 0.5).item() == approx(1.846574)
    # no valid candidate at all: 0, not NaN
    assert soft_state_value(torch.full((3,), INF), torch.zeros(3, dtype=torch.bool), q1, q2, 0.5).item() == 0.0


def test_td_targets_bootstrap_from_the_next_step_and_stop_at_the_end():
    rewards = torch.tensor([[1.0, 2.0, 3.0, 0.0]])
    values = torch.tensor([[10.0, 20.0, 30.0, 40.0]])
    valid = torch.tensor([[True, True, True, False]])
    # gamma .5: y0 = 1 + .5 * 20 = 11, y1 = 2 + .5 * 30 = 17, y2 = 3 (last step: terminal), padding 0
    close(td_targets(rewards, values, valid, 0.5), [[11.0, 17.0, 3.0, 0.0]])


def sac_inputs():
    """B = 1, T = 4 (3 valid steps + padding), C = 3, log_alpha = ln .5.

    step 0: 3 valid, logits [0, ln 2, 0] (pi [.25, .5, .25]), Q1 [2, 1, 0], Q2 [3, 0, 1], action 0
    step 1: 2 valid, logits [0, 0, -inf] (pi [.5, .5]),       Q1 [0, 1, 0], Q2 [0, 2.7, 0], action 1
    step 2: 1 valid, logits [0, -inf, -inf] (pi [1]),         Q1 [2, 0, 0], Q2 [1, 0, 0], action 0 (terminal)
    step 3: padding.
    Target network: step 1 Q1t [1, 3, 0], Q2t [2, 2, 0]; step 2 Q1t [4, 0, 0], Q2t [3, 0, 0]."""
    logits = torch.tensor([[[0.0, LN2, 0.0], [0.0, 0.0, INF], [0.0, INF, INF], [INF, INF, INF]]], requires_grad=True)
    mask = torch.tensor([[[True, True, True], [True, True, False], [True, False, False], [False, False, False]]])
    q1 = torch.tensor([[[2.0, 1.0, 0.0], [0.0, 1.0, 0.0], [2.0, 0.0, 0.0], [0.0, 0.0, 0.0]]], requires_grad=True)
    q2 = torch.tensor([[[3.0, 0.0, 1.0], [0.0, 2.7, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]], requires_grad=True)
    tq1 = torch.tensor([[[9.0, 9.0, 9.0], [1.0, 3.0, 0.0], [4.0, 0.0, 0.0], [0.0, 0.0, 0.0]]], requires_grad=True)
    tq2 = torch.tensor([[[9.0, 9.0, 9.0], [2.0, 2.0, 0.0], [3.0, 0.0, 0.0], [0.0, 0.0, 0.0]]], requires_grad=True)
    actions = torch.tensor([[0, 1, 0, 0]])
    rewards = torch.tensor([[1.0, 0.0, 2.0, 0.0]])
    valid = torch.tensor([[True, True, True, False]])
    log_alpha = torch.tensor(math.log(0.5), requires_grad=True)
    return dict(logits=logits, mask=mask, q1=q1, q2=q2, target_q1=tq1, target_q2=tq2, actions=actions,
                rewards=rewards, valid=valid, log_alpha=log_alpha)


def test_sac_critic_loss_and_targets():
    x = sac_inputs()
    out = sac_discrete_loss(**x, config=SACDiscreteConfig(gamma=0.9))
    # V(s1) = 1.846574 (as in the soft-value test); V(s2) = 1 * (min(4, 3) - .5 * 0) = 3
    # y0 = 1 + .9 * 1.846574 = 2.661916, y1 = 0 + .9 * 3 = 2.7, y2 = 2 (terminal)
    assert out["td_target_mean"].item() == approx((2.661916 + 2.7 + 2.0) / 3)
    # Q1 - y = [2 - 2.661916, 1 - 2.7, 2 - 2] -> squares [.438134, 2.89, 0], mean 1.109378
    # Q2 - y = [3 - 2.661916, 2.7 - 2.7, 1 - 2] -> squares [.114300, 0, 1], mean .371433
    assert out["critic"].item() == approx(1.480811)
    out["critic"].backward()
    # d/dQ1(s_t, a_t) = 2 (Q1 - y) / 3 = [-.441277, -1.133333, 0]; other candidates 0
    close(x["q1"].grad, [[[-0.441277, 0, 0], [0, -1.133333, 0], [0, 0, 0], [0, 0, 0]]])
    close(x["q2"].grad, [[[0.225389, 0, 0], [0, 0, 0], [-0.666667, 0, 0], [0, 0, 0]]])
    # the targets are constants: no gradient to the policy, the target network or alpha
    assert x["logits"].grad is None and x["target_q1"].grad is None and x["log_alpha"].grad is None


def test_sac_actor_loss_and_gradient():
    x = sac_inputs()
    out = sac_discrete_loss(**x, config=SACDiscreteConfig(gamma=0.9))
    # step 0: min Q = [2, 0, 0]; sum pi (.5 ln pi - minQ) = .5 * (-H0) - .25 * 2 = -.519860 - .5 = -1.019860
    # step 1: min Q = [0, 1];    .5 (.5 ln .5) + .5 (.5 ln .5 - 1) = -.346574 - .5 = -.846574
    # step 2: pi = 1, ln pi = 0, min Q = 1: -1
    # mean = (-1.019860 - .846574 - 1) / 3 = -.955478
    assert out["actor"].item() == approx(-0.955478)
    out["actor"].backward()
    # d/dz_k sum_c pi_c g_c (g = alpha ln pi - minQ, f = the step's value) = pi_k (g_k - f), / 3:
    # step 1: g = [-.346574, -1.346574], f = -.846574 -> [.5 * .5, .5 * -.5] / 3 = [.083333, -.083333]
    # step 2: one valid action -> 0; padding 0
    close(x["logits"].grad[0, 1:], [[0.083333, -0.083333, 0.0], [0, 0, 0], [0, 0, 0]])
    # step 0: g = [.5 ln .25 - 2, .5 ln .5, .5 ln .25] = [-2.693147, -.346574, -.693147], f = -1.019860
    # -> [.25 * -1.673287, .5 * .673287, .25 * .326713] / 3 = [-.139441, .112215, .027226]
    close(x["logits"].grad[0, 0], [-0.139441, 0.112215, 0.027226])
    assert x["q1"].grad is None and x["q2"].grad is None  # the actor's Qs are detached


def test_sac_temperature_loss_target_per_state_and_single_action_excluded():
    x = sac_inputs()
    out = sac_discrete_loss(**x, config=SACDiscreteConfig(gamma=0.9, target_entropy_scale=0.98))
    # H0 = 1.5 ln 2 = 1.039721 (target .98 ln 3 = 1.076640); H1 = ln 2 = .693147 (target .98 ln 2 = .679284);
    # step 2 has one valid action: excluded. mean (H - H_bar) = (-.036919 + .013863) / 2 = -.011528
    # alpha_loss = ln .5 * -.011528 = .007991
    assert out["alpha_loss"].item() == approx(0.007991)
    assert out["target_entropy"].item() == approx((1.076640 + 0.679284) / 2)
    assert out["alpha"].item() == approx(0.5)
    out["alpha_loss"].backward()
    assert x["log_alpha"].grad.item() == approx(-0.011528)  # < 0: a descent step raises alpha
    close(target_entropy(x["mask"], 0.98), [[1.076640, 0.679284, 0.0, 0.0]])


def test_sac_alpha_grows_below_target_entropy_and_shrinks_above():
    mask = torch.tensor([[[True, True], [True, False]]])  # step 1 has a single action: never counts
    valid = torch.tensor([[True, True]])
    zeros = torch.zeros(1, 2, 2)
    for logits, grows in ((torch.tensor([[[3.0, 0.0], [0.0, INF]]]), True),    # peaked: H < .98 ln 2
                          (torch.tensor([[[0.0, 0.0], [0.0, INF]]]), False)):  # uniform: H = ln 2 > .98 ln 2
        log_alpha = init_log_alpha(SACDiscreteConfig(init_alpha=1.0))
        opt = torch.optim.SGD([log_alpha], lr=0.1)
        out = sac_discrete_loss(logits, mask, zeros, zeros, zeros, zeros, torch.tensor([[0, 0]]), torch.zeros(1, 2),
                                valid, log_alpha)
        out["alpha_loss"].backward()
        opt.step()
        assert (log_alpha.item() > 0.0) == grows
    # only single-action states: the temperature loss is empty (0, no gradient)
    log_alpha = torch.tensor(0.0, requires_grad=True)
    out = sac_discrete_loss(torch.tensor([[[0.0, INF]]]), torch.tensor([[[True, False]]]), zeros[:, :1], zeros[:, :1],
                            zeros[:, :1], zeros[:, :1], torch.tensor([[0]]), torch.zeros(1, 1),
                            torch.tensor([[True]]), log_alpha)
    out["alpha_loss"].backward()
    assert out["alpha_loss"].item() == 0.0 and log_alpha.grad.item() == 0.0


def test_sac_demo_terms():
    x = sac_inputs()
    # cross-entropy on demo steps: (-ln .25 - ln .5 - ln 1) / 3 = (1.386294 + .693147) / 3 = ln 2
    out = sac_discrete_loss(**x, config=SACDiscreteConfig(demo_coef=2.0, demo_loss="ce"), demo=torch.tensor([True]))
    assert out["demo"].item() == approx(LN2)
    without = sac_discrete_loss(**sac_inputs(), config=SACDiscreteConfig())
    assert (out["loss"] - without["loss"]).item() == approx(2.0 * LN2)
    # margin 1.5: step 0 Q1 [2, 1, 0], a_E = 0: max(2, 2.5, 1.5) - 2 = .5; Q2 [3, 0, 1]: max(3, 1.5, 2.5) - 3 = 0
    # step 1 Q1 [0, 1], a_E = 1: max(1.5, 1) - 1 = .5; Q2 [0, 2.7]: 0; step 2: one action, 0 -> mean 1 / 3
    out = sac_discrete_loss(**sac_inputs(), config=SACDiscreteConfig(demo_coef=1.0, demo_margin=1.5),
                            demo=torch.tensor([[True, True, True, False]]))
    assert out["demo"].item() == approx(1.0 / 3.0)
    # not a demo episode: no term
    out = sac_discrete_loss(**sac_inputs(), config=SACDiscreteConfig(demo_coef=1.0), demo=torch.tensor([False]))
    assert out["demo"].item() == 0.0


def test_demo_margin_ignores_masked_candidates():
    q = torch.tensor([1.0, 0.5, 9.0], requires_grad=True)
    mask = torch.tensor([True, True, False])
    # a_E = 1, margin .8: max(1 + .8, .5) - .5 = 1.3 (the masked 9 is not a competitor)
    loss = demo_margin_loss(q, mask, torch.tensor(1), 0.8)
    assert loss.item() == approx(1.3)
    loss.backward()
    close(q.grad, [1.0, -1.0, 0.0])


def test_soft_update():
    torch.manual_seed(0)
    source = nn.Sequential(nn.Linear(2, 2), nn.BatchNorm1d(2))
    target = nn.Sequential(nn.Linear(2, 2), nn.BatchNorm1d(2))
    with torch.no_grad():
        for p in source.parameters():
            p.fill_(4.0)
        for p in target.parameters():
            p.fill_(0.0)
        source[1].running_mean.fill_(2.0)
        source[1].num_batches_tracked.fill_(7)
    soft_update(target, source, 0.25)
    for p in target.parameters():
        assert torch.allclose(p, torch.full_like(p, 1.0))      # .75 * 0 + .25 * 4
    assert torch.allclose(target[1].running_mean, torch.full((2,), 0.5))  # .75 * 0 + .25 * 2
    assert int(target[1].num_batches_tracked) == 7                   # integer buffers are copied
    soft_update(target, source, 1.0)
    for p, q in zip(target.parameters(), source.parameters()):
        assert torch.equal(p, q)
    with pytest.raises(ValueError, match="tau"):
        soft_update(target, source, 1.5)
    with pytest.raises(ValueError):
        soft_update(nn.Linear(2, 3), nn.Linear(2, 2), 0.5)


# --- ELBO ------------------------------------------------------------------------------------------------

def test_elbo_loss():
    kl = torch.tensor([[1.0, 2.0, 9.0]], requires_grad=True)
    recon = torch.tensor([[-0.5, 1.0, float("nan")]])
    valid = torch.tensor([[True, True, False]])
    # .5 * mean(1 + .5, 2 - 1) = .5 * 1.25 = .625; with kl_weight 2: .5 * mean(2.5, 3) = 1.375
    assert elbo_loss(kl, recon, valid, ELBOConfig(weight=0.5)).item() == approx(0.625)
    loss = elbo_loss(kl, recon, valid, ELBOConfig(weight=0.5, kl_weight=2.0))
    assert loss.item() == approx(1.375)
    loss.backward()
    close(kl.grad, [[0.5, 0.5, 0.0]])  # weight * kl_weight / N = .5 * 2 / 2


# --- masked entries and padding: no NaN, no gradient -------------------------------------------------------

def test_no_nan_and_no_gradient_at_masked_entries_in_every_loss():
    torch.manual_seed(0)
    B, T, C = 2, 4, 5
    mask = torch.rand(B, T, C) < 0.6
    mask[..., 0] = True
    mask[1, 2:] = False                        # padding steps: every candidate masked
    valid = mask.any(-1)
    logits = torch.randn(B, T, C).masked_fill(~mask, INF).requires_grad_()
    q1 = torch.randn(B, T, C).masked_fill(~mask, 0.0).requires_grad_()
    q2 = torch.randn(B, T, C).masked_fill(~mask, 0.0).requires_grad_()
    values = torch.randn(B, T, requires_grad=True)
    actions = torch.zeros(B, T, dtype=torch.long)
    rewards = torch.randn(B, T)
    log_alpha = torch.tensor(0.0, requires_grad=True)
    behaviour = torch.where(valid, torch.full((B, T), -1.0), torch.full((B, T), INF))
    losses = [
        bc_loss(logits, mask, actions, valid, BCConfig(label_smoothing=0.2))["loss"],
        dagger_loss(logits, mask, actions, valid)["loss"],
        reinforce_loss(logits, mask, values, actions, rewards, valid,
                       REINFORCEConfig(normalize_advantages=True, rho_bar=math.inf), behaviour)["loss"],
        sac_discrete_loss(logits, mask, q1, q2, q1.detach(), q2.detach(), actions, rewards, valid, log_alpha,
                          SACDiscreteConfig(demo_coef=1.0), demo=torch.tensor([True, False]))["loss"],
        sac_discrete_loss(logits, mask, q1, q2, q1.detach(), q2.detach(), actions, rewards, valid, log_alpha,
                          SACDiscreteConfig(demo_coef=1.0, demo_loss="ce"), demo=torch.tensor([True, True]))["loss"],
    ]
    for loss in losses:
        assert torch.isfinite(loss)
        loss.backward()
    for t in (logits, q1, q2, values, log_alpha):
        assert torch.isfinite(t.grad).all()
    assert (logits.grad[~mask] == 0).all() and (q1.grad[~mask] == 0).all() and (q2.grad[~mask] == 0).all()
    assert (values.grad[~valid] == 0).all()


# --- configs: a ValueError naming the field --------------------------------------------------------------

@pytest.mark.parametrize("cls, field, value", [
    (BCConfig, "label_smoothing", 1.0),
    (DAggerConfig, "beta0", 1.5),
    (DAggerConfig, "schedule", "cosine"),
    (DAggerConfig, "decay", 0.0),
    (DAggerConfig, "decay_iterations", 0),
    (REINFORCEConfig, "gamma", -0.1),
    (REINFORCEConfig, "rho_bar", 0.0),
    (REINFORCEConfig, "normalize_advantages", 1),
    (REINFORCEConfig, "ent_coef", float("nan")),
    (SACDiscreteConfig, "tau", 0.0),
    (SACDiscreteConfig, "target_entropy_scale", 1.2),
    (SACDiscreteConfig, "demo_loss", "hinge"),
    (SACDiscreteConfig, "init_alpha", -1.0),
    (ELBOConfig, "weight", -1.0),
])
def test_config_validation_names_the_field(cls, field, value):
    with pytest.raises(ValueError, match=field):
        cls(**{field: value})


def test_beta_min_above_beta0_is_rejected():
    with pytest.raises(ValueError, match="beta_min"):
        DAggerConfig(beta0=0.5, beta_min=0.6)


def test_on_track_labels_and_loss_against_hand_values():
    from vlndist.algos import OnTrackConfig, on_track_labels, on_track_loss

    # on a gold viewpoint, 1 m off (left out), 3 m off; the paper's 2 m margin and a 0.5 m "on" radius
    targets, labelled = on_track_labels(np.array([[0.0, 1.0, 3.0]]))
    assert targets.tolist() == [[1.0, 0.0, 0.0]] and labelled.tolist() == [[True, False, True]]
    targets, labelled = on_track_labels(np.array([[1.0]]), OnTrackConfig(on_m=1.5, off_m=2.0))
    assert targets.tolist() == [[1.0]] and labelled.tolist() == [[True]]
    with pytest.raises(ValueError, match="off_m must be >= 0.5"):
        OnTrackConfig(off_m=0.2)
    logits = torch.tensor([[2.0, 5.0, -1.0]], requires_grad=True)
    out = on_track_loss(logits, torch.tensor([[1.0, 0.0, 0.0]]), torch.tensor([[True, False, True]]))
    # mean over the two labelled steps of -log sigmoid(2) and -log(1 - sigmoid(-1)); the 1 m step is left out
    want = (math.log1p(math.exp(-2.0)) + math.log1p(math.exp(-1.0))) / 2
    close(out["loss"], want)
    close(out["accuracy"], 1.0)
    close(out["on_fraction"], 0.5)
    out["loss"].backward()
    sig = lambda z: 1 / (1 + math.exp(-z))  # noqa: E731
    close(logits.grad, [[(sig(2.0) - 1) / 2, 0.0, sig(-1.0) / 2]])


def test_reinforce_reports_the_baselines_explained_variance():
    import torch

    from vlndist.algos.reinforce import REINFORCEConfig, discounted_returns, reinforce_loss

    torch.manual_seed(0)
    B, T, C = 4, 5, 3
    logits, mask = torch.randn(B, T, C), torch.ones(B, T, C, dtype=torch.bool)
    actions, rewards = torch.randint(0, C, (B, T)), torch.randn(B, T)
    valid = torch.ones(B, T, dtype=torch.bool)
    cfg = REINFORCEConfig(gamma=0.9)
    returns = discounted_returns(rewards, valid, 0.9)
    perfect = reinforce_loss(logits, mask, returns.clone(), actions, rewards, valid, cfg)
    none = reinforce_loss(logits, mask, torch.zeros(B, T), actions, rewards, valid, cfg)
    assert float(perfect["explained_variance"]) == pytest.approx(1.0) and float(perfect["advantage_std"]) < 1e-6
    assert float(none["explained_variance"]) == pytest.approx(0.0, abs=1e-6)
    assert float(none["advantage_std"]) == pytest.approx(float(returns.std(unbiased=False)), rel=1e-5)
