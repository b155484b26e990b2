"""AST / AVAST: the attentive (variational) state tracker and its navigator.

Paper: "AVAST: Attentive Variational State Tracker in a Reinforced Navigator", section 4 (equation numbers below refer
to it). One step of :meth:`AVAST.act`:

1. Eq. 2, vision: cross-attention over the 36 views ``v_i = [feature_i; orientation_i]`` (orientation:
   ``(sin h, cos h, sin e, cos e)`` of the view relative to the agent, tiled 32 times) with the previous
   trajectory information ``h_{t-1}`` as the query: ``e^v = softmax(q_v K_v^T) V``.
2. Eq. 3, pose: ``e^p = f_p(p_t)``, ``p_t`` the agent's absolute heading / elevation tiled to 128 values.
3. The tracker (``config.tracker``):

   - ``"ast"`` (Eq. 7, 13): an LSTM ``h_t = g_tau([e^v; e^p], h_{t-1})`` and ``s^tau_t = h_t``;
   - ``"avast"`` (Eqs. 8-11, a VRNN after Chung et al. 2015): prior ``p(s | h_{t-1})`` (Eq. 9), posterior
     ``q(s | [e^v; e^p], h_{t-1})`` (Eq. 10), both diagonal Gaussians; ``s^tau_t`` is drawn from the
     posterior by reparameterisation (training) or is its mean (``eval()``); the aggregation LSTM reads
     ``[e^v; e^p; s^tau_t]`` (Eq. 8); the likelihood ``p(v_{t, i_hat} | s^tau_t, h_{t-1})`` (Eq. 11) is a
     diagonal Gaussian over the *intention view* (feature + orientation of the view the agent moves
     toward).

4. Eq. 4, attentive summarisation: ``s^u_t = softmax(q_u K_u^T) V_u`` over the instruction with ``h_t``
   as the query (``K_u``, ``V_u`` are computed once per episode in :meth:`AVAST.encode_language`).
5. The policy ``pi(a | [s^u_t; s^tau_t])`` (Eqs. 12, 14): a bilinear score between the belief state and
   each candidate's embedding (its view feature + tiled orientation; STOP has a learned embedding), a
   value head on the belief state, and twin Q heads (SAC-discrete) on ``[belief state; candidate]``.

**External memory** (``memory: true``; "11-777 Vision Language Navigation R2R: external memory,
contrastive alignment and DAgger", section 3.1, after Hill et al. 2020): one slot per step, cleared per
episode (the slots live in the recurrent state; at most ``memory_slots`` are kept, the oldest dropped first).
Write (3.1.1): the 36 views attended by the text state ``s^u_t`` give ``f~``; ``m_t = tanh(W_m [f~; s^u_t])`` is
appended. Read (3.1.2): the decoder output (the belief state ``s_t``) is the query of an attention over
``m_1..t``; the readout ``r_t`` goes through the memory's LSTM, whose output is concatenated with the query
and projected back to its size: ``o_t = W_o [LSTM(r_t); s_t]``, which the policy, value and Q heads read
instead of ``s_t``. State with memory: ``(h, c, slots (B, S, memory_dim), count (B,), h^m, c^m)``.

**Contrastive joint representation** (``alignment: true``; the same paper, section 3.2): the policy holds an
:class:`~vlndist.models.alignment.AlignmentModel` of its own (``alignment_dim``: its joint representation);
at each step its joint representation of the instruction and the current panorama is appended to the
tracker's input (``[e^v; e^p; j_t]``), detached: ``algo: contrastive`` pre-trains it on aligned and
misaligned pairs, and the navigator reads it as a feature (untrained, it is a fixed random projection).

**Keyed noise.** The posterior sample's noise is a pure function of ``inputs.key = (episode, step)``,
``config.noise_seed`` and the latent index (a splitmix64 hash of the key, then Box-Muller: see
:func:`keyed_normal`). Re-evaluating a stored episode on the learner therefore redraws exactly the noise
the rollout worker used, on any device, with no generator state to ship; ``evaluate`` equals acting step
by step. Keys should be unique per decision (episode ids unique across rollout workers), or two
decisions share their noise. Dropout (``dropout``, ``feature_dropout``; 0 by default) uses torch's
global generator and is *not* reproduced on re-evaluation.

**The ELBO (Eq. 16) and the taken action.** The likelihood target, the intention view, depends on the
action, which is not known when acting. Design: ``act`` evaluates the likelihood of *every* candidate's
view under the one decoded Gaussian (it depends on ``s^tau_t`` and ``h_{t-1}`` only, as in Eq. 11) and puts
it in ``aux``; the learner picks the taken action's entry. ``aux`` holds, per step:

- ``kl`` (B,): ``KL(q(s_t | ...) || p(s_t | h_{t-1}))``, in nats;
- ``recon_logp`` (B, C): ``ln p(v_c | s^tau_t, h_{t-1})`` of candidate ``c``'s view (0 where it has none);
- ``recon_mask`` (B, C) bool: candidates that have an intention view (valid moves; not STOP, not pads).
  A STOP moves toward no view, so a step that stops contributes only its KL term.

All three are zeros for ``ast``. :meth:`AVAST.elbo_terms` and `vlndist.algos.elbo_loss` (as the learner composes them) turn an
:meth:`~vlndist.models.core.Policy.evaluate` output plus the taken actions into the ELBO loss.

Choices the paper leaves open: Eqs. 2 and 4 are scaled by ``1 / sqrt(attn_dim)`` (Vaswani et al.);
``h_0 = tanh(g_tau0(h_L^u))`` and ``c_0 = c_L^u`` (the text under Eq. 6 also says both come from the
encoder); the Gaussians' log-variances are squashed into (-6, 6) for stability; the posterior / prior /
decoder are one-hidden-layer MLPs.

The paper prints the KL of Eq. 16 as ``D_KL(p(s_t | o_<t, s_<t) || q(s_t | o_<=t, s_<t))`` (prior first).
The ELBO's KL term is the other way round, ``KL(q || p)`` (posterior first), as in Chung et al. (2015);
that is what :func:`gaussian_kl` is called with here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.rnn import pack_padded_sequence, pad_packed_sequence

from .alignment import AlignmentConfig, AlignmentModel
from .core import Language, Policy, StepOutput, feature_dropout, masked_logits
from .inputs import StepInputs

TRACKERS = ("ast", "avast")
ANGLE_VALUES = 4  # sin h, cos h, sin e, cos e
LOGVAR_BOUND = 6.0  # log-variances are squashed into (-6, 6): std in (0.05, 20)
_SEED_MAX = 2**32 - 1


@dataclass(frozen=True)
class AVASTConfig:
    """Hyper-parameters of :class:`AVAST` (defaults: small enough to train on a CPU).

    ``tracker``: ``"avast"`` (VRNN, Eqs. 8-11) or ``"ast"`` (LSTM, Eq. 7). ``word_dim``: word embedding;
    ``hidden``: the instruction LSTM and the tracker LSTM (one size: the tracker's initial cell is the
    encoder's last cell); ``latent``: ``s^tau`` of the VRNN; ``angle_dim``: an orientation tiled to this many
    values (128 in the paper; a multiple of 4); ``pose_dim``: ``e^p``; ``attn_dim``: the query / key size of
    Eqs. 2 and 4; ``cand_dim``: a candidate's embedding; ``head_hidden``: the value and Q MLPs.
    ``dropout``: on the belief state; ``feature_dropout``: on the view features. ``elbo_weight``: the ELBO's
    weight in the learner's ELBO term (divided by :attr:`AVAST.observation_size`); ``kl_weight``: the KL's weight inside the ELBO (beta; 1 = Eq. 16).
    ``noise_seed``: a 32-bit seed mixed into the keyed posterior noise. ``memory``: the external memory
    (module doc); ``memory_dim``: a slot's size and the memory LSTM's; ``memory_slots``: slots kept (at least
    the episode's decisions, or the oldest are dropped). ``alignment``: the contrastive joint representation
    (module doc); ``alignment_dim``: its size."""

    tracker: str = "avast"
    word_dim: int = 64
    hidden: int = 128
    latent: int = 64
    angle_dim: int = 128
    pose_dim: int = 64
    attn_dim: int = 64
    cand_dim: int = 64
    head_hidden: int = 64
    dropout: float = 0.0
    feature_dropout: float = 0.0
    elbo_weight: float = 1.0
    kl_weight: float = 1.0
    noise_seed: int = 0
    memory: bool = False
    memory_dim: int = 128
    memory_slots: int = 32
    alignment: bool = False
    alignment_dim: int = 64

    def __post_init__(self):
        if self.tracker not in TRACKERS:
            raise ValueError(f"tracker must be one of {TRACKERS}, got {self.tracker!r}")
        for name in ("memory", "alignment"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be true or false, got {getattr(self, name)!r}")
        for name in ("word_dim", "hidden", "latent", "angle_dim", "pose_dim", "attn_dim", "cand_dim", "head_hidden",
                     "memory_dim", "memory_slots", "alignment_dim"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if self.angle_dim % ANGLE_VALUES:
            raise ValueError(f"angle_dim must be a multiple of {ANGLE_VALUES}, got {self.angle_dim}")
        for name in ("dropout", "feature_dropout"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not 0.0 <= v < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {v!r}")
        for name in ("elbo_weight", "kl_weight"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not (v >= 0.0 and math.isfinite(v)):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        seed = self.noise_seed
        if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed <= _SEED_MAX:
            raise ValueError(f"noise_seed must be an integer in [0, 2**32), got {self.noise_seed!r}")

    @property
    def angle_reps(self) -> int:
        return self.angle_dim // ANGLE_VALUES


# --- small pieces ------------------------------------------------------------------------------------

def tile_angle(angle: torch.Tensor, reps: int) -> torch.Tensor:
    """(*, 4) -> (*, 4 * reps): the paper's orientation feature, ``[a, a, ..., a]``."""
    return angle.repeat((1,) * (angle.dim() - 1) + (reps,))


class TiledLinear(nn.Module):
    """``Linear([x; tile(angle, reps)])`` without building the tiled angle: the ``reps`` weight columns
    that meet the same angle value are summed first. Same parameters and same result as the literal
    layer (``tests/test_avast.py`` checks it), at the cost of a 4-wide input instead of ``4 * reps``."""

    def __init__(self, feat_dim: int, angle_dim: int, out_dim: int, bias: bool = True):
        super().__init__()
        self.feat_dim, self.reps = feat_dim, angle_dim // ANGLE_VALUES
        self.feat = nn.Linear(feat_dim, out_dim, bias=bias) if feat_dim else None
        self.angle = nn.Linear(angle_dim, out_dim, bias=bias and not feat_dim)

    def angle_weight(self) -> torch.Tensor:
        """(out, 4): the tiled weight folded onto the 4 angle values."""
        w = self.angle.weight
        return w.view(w.shape[0], self.reps, ANGLE_VALUES).sum(1)

    def forward(self, feat: torch.Tensor | None, angle: torch.Tensor) -> torch.Tensor:
        y = F.linear(angle, self.angle_weight(), self.angle.bias)
        return y if self.feat is None else y + self.feat(feat)

    def transposed(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``q W`` split as (feature part (*, D), folded angle part (*, 4)): ``q . (W v) = (q W) . v``."""
        return q @ self.feat.weight, q @ self.angle_weight()


def mlp(inp: int, hidden: int, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(inp, hidden), nn.ReLU(), nn.Linear(hidden, out))


def bounded_logvar(raw: torch.Tensor) -> torch.Tensor:
    return LOGVAR_BOUND * torch.tanh(raw / LOGVAR_BOUND)


def gaussian_kl(mu_q: torch.Tensor, logvar_q: torch.Tensor, mu_p: torch.Tensor, logvar_p: torch.Tensor) -> torch.Tensor:
    """``KL(N(mu_q, var_q) || N(mu_p, var_p))`` of diagonal Gaussians, summed over the last dim. The
    ELBO's KL (Chung et al. 2015, Eq. 16 with the arguments in the usual order): posterior first."""
    return 0.5 * (logvar_p - logvar_q + (logvar_q.exp() + (mu_q - mu_p).pow(2)) / logvar_p.exp() - 1.0).sum(-1)


def gaussian_logp(x: torch.Tensor, mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """``ln N(x; mu, diag(exp(logvar)))``, summed over the last dim (broadcasting)."""
    return -0.5 * ((x - mu).pow(2) * torch.exp(-logvar) + logvar + math.log(2 * math.pi)).sum(-1)


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1, _MIX2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)
_S8, _S27, _S30, _S31, _S40, _LOW24 = (np.uint64(v) for v in (8, 27, 30, 31, 40, 0xFFFFFF))


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """The splitmix64 finaliser (Steele et al. 2014) on uint64 arrays (numpy's uint64 arithmetic wraps:
    defined, the same on every machine)."""
    z = (x ^ (x >> _S30)) * _MIX1
    z = (z ^ (z >> _S27)) * _MIX2
    return z ^ (z >> _S31)


def keyed_normal(key: torch.Tensor, n: int, seed: int = 0) -> torch.Tensor:
    """Standard normal noise (*, n) float32 on ``key``'s device, a pure function of ``key`` (*, K) int64
    (``StepInputs.key``: K = 2, (episode, step); every column is hashed, so a caller may add columns, e.g.
    a rollout id), ``seed`` and the position: the same key gives the same noise on every call, process
    and device; another key or seed gives independent noise.

    The row's 64-bit state is ``mix(... mix(mix(seed + G) ^ key_0) ^ key_1 ...)``; its k-th output is the
    splitmix64 stream ``mix(state + k G)``, each output split into two 24-bit uniforms for one Box-Muller
    pair. The integer part is exact everywhere; the float32 ``log`` / ``cos`` / ``sin`` may round a last
    bit differently on another CPU. Computed with numpy on the host (a GPU key is copied over once per
    call: :meth:`AVAST.evaluate` draws all T steps in one call)."""
    k = np.ascontiguousarray(key.detach().to("cpu", torch.int64).numpy()).view(np.uint64)
    pairs = (n + 1) // 2
    with np.errstate(over="ignore"):
        state = _splitmix64(np.uint64(seed) + _GOLDEN)
        for j in range(k.shape[-1]):
            state = _splitmix64(state ^ k[..., j])
        bits = _splitmix64(state[..., None] + np.arange(1, pairs + 1, dtype=np.uint64) * _GOLDEN)
    scale = np.float32(1.0 / (1 << 24))
    u1 = ((bits >> _S40).astype(np.float32) + np.float32(0.5)) * scale  # in (0, 1): log is finite
    u2 = (((bits >> _S8) & _LOW24).astype(np.float32) + np.float32(0.5)) * scale
    r = np.sqrt(np.float32(-2.0) * np.log(u1))
    theta = np.float32(2.0 * math.pi) * u2
    z = np.concatenate([r * np.cos(theta), r * np.sin(theta)], axis=-1)[..., :n]
    return torch.from_numpy(np.ascontiguousarray(z)).to(key.device)


class QHead(nn.Module):
    """``Q(s, c) = w . relu(W [s; e_c] + b) + b'``, with the first layer split into a state part (once per
    row) and a candidate part (once per candidate): equal to the MLP on the concatenation."""

    def __init__(self, state_dim: int, cand_dim: int, hidden: int):
        super().__init__()
        self.state = nn.Linear(state_dim, hidden)
        self.cand = nn.Linear(cand_dim, hidden, bias=False)
        self.out = nn.Linear(hidden, 1)

    def forward(self, state: torch.Tensor, cand: torch.Tensor) -> torch.Tensor:
        return self.out(F.relu(self.state(state).unsqueeze(-2) + self.cand(cand))).squeeze(-1)


# --- the model -----------------------------------------------------------------------------------------

class AVAST(Policy):
    """AST / AVAST state tracker + navigator (see the module doc). State: ``(h, c)`` of the tracker LSTM,
    each (B, hidden), and with ``memory`` the memory's slots, slot count and LSTM state."""

    name = "avast"

    def __init__(self, config: AVASTConfig, vocab_size: int, feature_dim: int):
        super().__init__(config, vocab_size, feature_dim)
        c = config
        H, A, D, Z = c.hidden, c.attn_dim, feature_dim, c.latent
        self.variational = c.tracker == "avast"
        view_dim = D + c.angle_dim  # v_i = [v^ResNet; v^Orientation]
        obs_dim = view_dim + c.pose_dim + (c.alignment_dim if c.alignment else 0)  # [e^v; e^p (; j_t)]
        if c.alignment:
            self.alignment = AlignmentModel(AlignmentConfig(word_dim=c.word_dim, hidden=H // 2 or 1,
                                                            joint_dim=c.alignment_dim), vocab_size, D)
        # Eq. 1: f_u over word embeddings, g_tau0 for h_0^tau
        self.embed = nn.Embedding(vocab_size, c.word_dim, padding_idx=0)
        self.f_u = nn.LSTM(c.word_dim, H, batch_first=True)
        self.g_tau0 = nn.Linear(H, H)
        # Eq. 2: W_v^q, W_v^k (a key bias would add the same q.b to every view: it cancels in the softmax)
        self.view_query = nn.Linear(H, A, bias=False)
        self.view_key = TiledLinear(D, c.angle_dim, A, bias=False)
        # Eq. 3: f_p
        self.f_p = TiledLinear(0, c.angle_dim, c.pose_dim)
        # Eq. 4: W_u^q, W_u^k, W_u^v
        self.word_query = nn.Linear(H, A, bias=False)
        self.word_key = nn.Linear(H, A, bias=False)
        self.word_value = nn.Linear(H, H, bias=False)
        if self.variational:
            self.prior = mlp(H, H, 2 * Z)  # Eq. 9
            self.posterior = mlp(obs_dim + H, H, 2 * Z)  # Eq. 10
            self.decoder = mlp(Z + H, H, 2 * view_dim)  # Eq. 11
            self.g_tau = nn.LSTMCell(obs_dim + Z, H)  # Eq. 8
            belief_dim = H + Z
        else:
            self.g_tau = nn.LSTMCell(obs_dim, H)  # Eq. 7
            belief_dim = H + H
        # the policy over candidates, value and twin Q heads
        self.cand_embed = TiledLinear(D, c.angle_dim, c.cand_dim)
        self.stop_embed = nn.Parameter(torch.randn(c.cand_dim) * 0.1)
        self.policy_proj = nn.Linear(belief_dim, c.cand_dim)
        self.value_head = mlp(belief_dim, c.head_hidden, 1)
        self.q1_head = QHead(belief_dim, c.cand_dim, c.head_hidden)
        self.q2_head = QHead(belief_dim, c.cand_dim, c.head_hidden)
        self.drop = nn.Dropout(c.dropout)
        self.belief_dim = belief_dim
        if c.memory:
            M = c.memory_dim
            self.mem_view_query = nn.Linear(H, A, bias=False)  # 3.1.1: the text state's query over the views
            self.mem_view_key = TiledLinear(D, c.angle_dim, A, bias=False)
            self.mem_write = nn.Linear(view_dim + H, M)  # m_t = tanh(W_m [f~; s^u_t])
            self.mem_query = nn.Linear(belief_dim, A, bias=False)  # 3.1.2: the decoder output as the query
            self.mem_key = nn.Linear(M, A, bias=False)
            self.mem_lstm = nn.LSTMCell(M, M)
            self.mem_out = nn.Linear(M + belief_dim, belief_dim)  # o_t = W_o [LSTM(r_t); query]

    # --- language ------------------------------------------------------------------------------------
    def encode_language(self, tokens: torch.Tensor, lengths: torch.Tensor) -> Language:
        """Eq. 1. ``tokens`` (B, L) long (padding id 0), ``lengths`` (B,) in [1, L]: packed, so the
        padding never reaches the LSTM. ``extra``: ``h0`` = g_tau0(h_L^u) (tanh), ``c0`` = the encoder's
        last cell (text under Eq. 6), and the instruction keys / values of Eq. 4 (once per episode)."""
        B, L = tokens.shape
        lens = lengths.detach().to("cpu", torch.long)
        if B and (int(lens.min()) < 1 or int(lens.max()) > L):
            raise ValueError(f"instruction lengths must be in [1, {L}], got {lens.tolist()}")
        packed = pack_padded_sequence(self.embed(tokens.long()), lens, batch_first=True, enforce_sorted=False)
        out, (h_n, c_n) = self.f_u(packed)
        Hu, _ = pad_packed_sequence(out, batch_first=True, total_length=L)
        mask = torch.arange(L, device=tokens.device) < lengths.to(tokens.device).unsqueeze(-1)
        h_last, c_last = h_n[-1], c_n[-1]
        extra = {"h0": torch.tanh(self.g_tau0(h_last)), "c0": c_last,
                 "word_keys": self.word_key(Hu), "word_values": self.word_value(Hu)}
        if self.config.alignment:
            extra["align_u"] = self.alignment.encode(tokens, lengths)
        return Language(tokens=Hu, mask=mask, summary=h_last, extra=extra)

    def initial_state(self, language: Language):
        h0, c0 = language.extra["h0"], language.extra["c0"]
        if not self.config.memory:
            return h0, c0
        B, S, M = h0.shape[0], self.config.memory_slots, self.config.memory_dim
        z = h0.new_zeros(B, M)
        return h0, c0, h0.new_zeros(B, S, M), h0.new_zeros(B), z, z.clone()

    recurrent = True

    def _state_sizes(self) -> list[int]:
        c = self.config
        H = c.hidden
        return [H, H] if not c.memory else [H, H, c.memory_slots * c.memory_dim, 1, c.memory_dim, c.memory_dim]

    def state_vector(self, state) -> torch.Tensor:
        """``[h; c]`` of the tracker LSTM, (B, 2 hidden); with memory also the slots (flattened), the slot
        count and the memory LSTM's ``[h^m; c^m]``."""
        if not self.config.memory:
            return torch.cat(state, dim=-1)
        h, c, slots, count, hm, cm = state
        return torch.cat([h, c, slots.flatten(-2), count.unsqueeze(-1).to(h.dtype), hm, cm], dim=-1)

    def state_from_vector(self, vector: torch.Tensor, language: Language):
        sizes = self._state_sizes()
        if vector.shape[-1] != sum(sizes):
            raise ValueError(f"a stored avast state has {sum(sizes)} values, got {vector.shape[-1]}")
        h0 = language.extra["h0"]
        parts = vector.to(device=h0.device, dtype=h0.dtype).split(sizes, dim=-1)
        if not self.config.memory:
            return parts[0], parts[1]
        h, c, slots, count, hm, cm = parts
        slots = slots.reshape(*slots.shape[:-1], self.config.memory_slots, self.config.memory_dim)
        return h, c, slots, count.squeeze(-1).round(), hm, cm

    # --- the external memory ---------------------------------------------------------------------------
    def memory_write(self, text: torch.Tensor, pano: torch.Tensor, view_angle: torch.Tensor, slots: torch.Tensor,
                     count: torch.Tensor):
        """3.1.1: ``f~`` = the 36 views attended with the text state ``text`` (B, hidden) as the query;
        ``m_t = tanh(W_m [f~; text])`` appended after the ``count`` filled slots (when all are full, the oldest
        is dropped). Returns (slots, count, m_t, the view weights (B, 36))."""
        qf, qa = self.mem_view_key.transposed(self.mem_view_query(text))
        scores = (pano @ qf.unsqueeze(-1)).squeeze(-1) + (view_angle @ qa.unsqueeze(-1)).squeeze(-1)
        alpha = torch.softmax(scores * (self.config.attn_dim ** -0.5), dim=-1)
        f_feat, f_angle = (alpha.unsqueeze(-2) @ pano).squeeze(-2), (alpha.unsqueeze(-2) @ view_angle).squeeze(-2)
        m = torch.tanh(self.mem_write(torch.cat([f_feat, tile_angle(f_angle, self.config.angle_reps), text], -1)))
        S = slots.shape[1]
        count = count.round().clamp(0, S)  # a state from outside (a client's /v1/act state) stays in range
        full = count >= S
        slots = torch.where(full[:, None, None], torch.roll(slots, -1, dims=1), slots)
        at = count.clamp(max=S - 1).long()
        keep = torch.arange(S, device=slots.device)[None, :] != at[:, None]
        slots = torch.where(keep.unsqueeze(-1), slots, m.unsqueeze(1))
        return slots, (count + 1).clamp(max=S), m, alpha

    def memory_read(self, query: torch.Tensor, slots: torch.Tensor, count: torch.Tensor, hm: torch.Tensor,
                    cm: torch.Tensor):
        """3.1.2: attention of ``query`` (B, belief) over the filled slots (``count`` >= 1), the readout
        through the memory's LSTM, ``o_t = W_o [LSTM(r_t); query]``. Returns (o_t, h^m, c^m, slot weights)."""
        scores = (self.mem_key(slots) @ self.mem_query(query).unsqueeze(-1)).squeeze(-1) * (self.config.attn_dim ** -0.5)
        filled = torch.arange(slots.shape[1], device=slots.device)[None, :] < count[:, None]
        beta = torch.softmax(scores.masked_fill(~filled, float("-inf")), dim=-1)
        r = (beta.unsqueeze(-2) @ slots).squeeze(-2)
        hm, cm = self.mem_lstm(r, (hm, cm))
        return self.mem_out(torch.cat([hm, query], dim=-1)), hm, cm, beta

    # --- one step --------------------------------------------------------------------------------------
    def attend_views(self, h_prev: torch.Tensor, pano: torch.Tensor, view_angle: torch.Tensor):
        """Eq. 2: ``e^v = softmax(q_v K_v^T / sqrt(A)) V`` with ``q_v = h_{t-1} W_v^q``, ``K_v = V W_v^k``.
        Computed as ``(q_v W_v^k) . v_i`` so no (36, A) key matrix is built. Returns e^v as (feature part
        (B, D), angle part (B, 4)); the full e^v is ``[feature; tile(angle)]``."""
        qf, qa = self.view_key.transposed(self.view_query(h_prev))
        scores = (pano @ qf.unsqueeze(-1)).squeeze(-1) + (view_angle @ qa.unsqueeze(-1)).squeeze(-1)
        alpha = torch.softmax(scores * (self.config.attn_dim ** -0.5), dim=-1).unsqueeze(-2)  # (B, 1, 36)
        return (alpha @ pano).squeeze(-2), (alpha @ view_angle).squeeze(-2)

    def summarise(self, language: Language, h: torch.Tensor) -> torch.Tensor:
        """Eq. 4: ``s^u = softmax(q_u K_u^T / sqrt(A)) V_u``, query ``h_t^tau``, padding masked out."""
        q = self.word_query(h).unsqueeze(-1)  # (B, A, 1)
        scores = (language.extra["word_keys"] @ q).squeeze(-1) * (self.config.attn_dim ** -0.5)
        alpha = torch.softmax(scores.masked_fill(~language.mask, float("-inf")), dim=-1)
        return (alpha.unsqueeze(-2) @ language.extra["word_values"]).squeeze(-2)

    def candidate_embeddings(self, inputs: StepInputs) -> torch.Tensor:
        """(B, C, cand_dim): f_c([cand_feat; tile(cand_angle)]); STOP's is learned."""
        feat = inputs.cand_feat
        feat = feature_dropout(feat, self.config.feature_dropout, self.training)
        emb = self.cand_embed(feat, inputs.cand_angle)
        return torch.where(inputs.stop_mask.unsqueeze(-1), self.stop_embed, emb)

    def posterior_noise(self, inputs: StepInputs) -> torch.Tensor:
        """The reparameterisation noise of this step: keyed by ``inputs.key`` (see :func:`keyed_normal`)."""
        return keyed_normal(inputs.key, self.config.latent, self.config.noise_seed).to(inputs.pano.dtype)

    def act(self, language: Language, state, inputs: StepInputs, only_logits: bool = False) -> StepOutput:
        """One decision per row (``inputs`` with leading dims (B,); ``state`` ``None`` = the start).
        ``only_logits``: the logits and the new state only (no prior, decoder, value or Q heads)."""
        noise = self.posterior_noise(inputs) if self.stochastic else None
        return self.step(language, state, inputs, noise, only_logits)

    @property
    def stochastic(self) -> bool:
        """Whether ``s^tau`` is sampled now: AVAST in training mode (``eval()``: the posterior mean)."""
        return self.variational and self.training

    def evaluate(self, language: Language, inputs: StepInputs, valid: torch.Tensor, state=None) -> StepOutput:
        """:meth:`step` through time (inputs (B, T)) from ``state`` (None: the initial state), exactly as
        acting step by step would (the keyed noise of all T steps is drawn in one call). ``valid`` is not
        needed: the recurrence only runs forward, so padded steps after an episode's end change none of its
        real steps."""
        B, T = inputs.lead
        noise = self.posterior_noise(inputs) if self.stochastic else None
        state = self.initial_state(language) if state is None else state
        outs = []
        for t in range(T):
            out = self.step(language, state, inputs.select((slice(None), t)), None if noise is None else noise[:, t])
            outs.append(out)
            state = out.state
        stack = lambda k: torch.stack([getattr(o, k) for o in outs], dim=1)  # noqa: E731
        aux = {k: torch.stack([o.aux[k] for o in outs], dim=1) for k in outs[0].aux} if outs else {}
        return StepOutput(stack("logits"), stack("value"), stack("q1"), stack("q2"), state, aux)

    def step(self, language: Language, state, inputs: StepInputs, noise: torch.Tensor | None,
             only_logits: bool = False) -> StepOutput:
        """Eqs. 2-4 and 7-11 for one step; ``noise`` (B, latent): the reparameterisation noise (AVAST in
        training mode), ``None``: use the posterior mean. ``only_logits``: leave out what only the learner
        uses (the prior and KL, Eq. 9; the likelihood, Eq. 11; the value and Q heads)."""
        c = self.config
        state = self.initial_state(language) if state is None else state
        h_prev, c_prev = state[0], state[1]
        pano = feature_dropout(inputs.pano, c.feature_dropout, self.training)
        ev_feat, ev_angle = self.attend_views(h_prev, pano, inputs.view_angle)  # Eq. 2
        e_p = torch.tanh(self.f_p(None, inputs.pose))  # Eq. 3
        parts = [ev_feat, tile_angle(ev_angle, c.angle_reps), e_p]  # [e^v; e^p]
        if c.alignment:  # the pre-trained joint representation of the instruction and this panorama, as a feature
            parts.append(self.alignment(language.extra["align_u"], inputs.pano)[1].detach())
        obs = torch.cat(parts, dim=-1)
        B, C = inputs.cand_mask.shape
        if self.variational:
            mu_q, lv_q = self.posterior(torch.cat([obs, h_prev], dim=-1)).chunk(2, dim=-1)  # Eq. 10
            lv_q = bounded_logvar(lv_q)
            s_tau = mu_q if noise is None else mu_q + torch.exp(0.5 * lv_q) * noise  # reparameterisation
            h, cell = self.g_tau(torch.cat([obs, s_tau], dim=-1), (h_prev, c_prev))  # Eq. 8
        else:
            h, cell = self.g_tau(obs, (h_prev, c_prev))  # Eq. 7
            s_tau = h
        s_u = self.summarise(language, h)  # Eq. 4
        belief = torch.cat([s_u, s_tau], dim=-1)  # s_t = [s^u; s^tau]
        new_state = (h, cell)
        if c.memory:  # write m_t, then read m_1..t with the belief state as the query
            slots, count, _, _ = self.memory_write(s_u, pano, inputs.view_angle, state[2], state[3])
            belief, hm, cm, _ = self.memory_read(belief, slots, count, state[4], state[5])
            new_state = (h, cell, slots, count, hm, cm)
        if c.dropout > 0:
            belief = self.drop(belief)
        emb = self.candidate_embeddings(inputs)
        scores = (emb @ self.policy_proj(belief).unsqueeze(-1)).squeeze(-1)
        logits = masked_logits(scores, inputs.cand_mask)
        if only_logits:
            return StepOutput(logits, None, None, None, new_state, {})
        if self.variational:
            mu_p, lv_p = self.prior(h_prev).chunk(2, dim=-1)  # Eq. 9
            kl = gaussian_kl(mu_q, lv_q, mu_p, bounded_logvar(lv_p))  # KL(q || p): see the module doc
            recon_logp, recon_mask = self.intention_logp(s_tau, h_prev, inputs)  # Eq. 11
        else:
            kl = h.new_zeros(B)
            recon_logp, recon_mask = h.new_zeros(B, C), torch.zeros_like(inputs.cand_mask)
        value = self.value_head(belief).squeeze(-1)
        q1 = self.q1_head(belief, emb).masked_fill(~inputs.cand_mask, 0.0)
        q2 = self.q2_head(belief, emb).masked_fill(~inputs.cand_mask, 0.0)
        aux = {"kl": kl, "recon_logp": recon_logp, "recon_mask": recon_mask}
        return StepOutput(logits, value, q1, q2, new_state, aux)

    def intention_logp(self, s_tau: torch.Tensor, h_prev: torch.Tensor, inputs: StepInputs):
        """Eq. 11 for every candidate at once: ``ln p(v_c | s^tau_t, h_{t-1})``, ``v_c = [cand_feat_c;
        tile(cand_angle_c)]`` the view candidate ``c`` moves toward, under the decoded diagonal Gaussian.
        Returns (recon_logp (B, C), recon_mask (B, C)); entries outside the mask are 0. The per-row terms
        (``log det``, the inverse variances) are computed once, not once per candidate."""
        D, reps = self.feature_dim, self.config.angle_reps
        mu, lv = self.decoder(torch.cat([s_tau, h_prev], dim=-1)).chunk(2, dim=-1)
        lv = bounded_logvar(lv)
        w = torch.exp(-lv).unsqueeze(-2)  # 1 / var, (B, 1, D + angle_dim)
        mu = mu.unsqueeze(-2)
        sq = ((inputs.cand_feat - mu[..., :D]).pow(2) * w[..., :D]).sum(-1)
        sq = sq + ((tile_angle(inputs.cand_angle, reps) - mu[..., D:]).pow(2) * w[..., D:]).sum(-1)
        logp = -0.5 * (sq + (lv.sum(-1) + lv.shape[-1] * math.log(2 * math.pi)).unsqueeze(-1))
        recon_mask = inputs.cand_mask & ~inputs.stop_mask
        return logp.masked_fill(~recon_mask, 0.0), recon_mask

    # --- the ELBO (Eq. 16) ---------------------------------------------------------------------------------
    @property
    def observation_size(self) -> int:
        """Values per reconstructed intention view (feature + orientation): the learner divides the ELBO
        by it (nats per observed value), so the loss weight does not depend on D."""
        return self.feature_dim + self.config.angle_dim

    def elbo_terms(self, out: StepOutput, actions: torch.Tensor, valid: torch.Tensor) -> dict:
        """Per step (leading dims of ``actions``, e.g. (B, T)), from an ``act`` / ``evaluate`` output and
        the actions taken: ``recon`` = ln p(intention view of the taken action) (0 for STOP), ``kl``, and
        ``elbo = recon - kl_weight * kl``; all 0 where ``valid`` is False."""
        a = actions.long().clamp(min=0).unsqueeze(-1)
        valid = valid.bool()
        moved = out.aux["recon_mask"].gather(-1, a).squeeze(-1) & valid
        recon = out.aux["recon_logp"].gather(-1, a).squeeze(-1).masked_fill(~moved, 0.0)
        kl = out.aux["kl"].masked_fill(~valid, 0.0)
        return {"recon": recon, "kl": kl, "elbo": recon - self.config.kl_weight * kl}
