"""``/v1/act`` for a client that brings its own features (a robot on a graph the server does not know).

The signed state holds the trajectory tree (each node's viewpoint id, parent, depth and the move that
reached it), each node's pooled feature (float16), the pointer, the history and the move chosen last; each
call grows the tree by the env's rules and builds the step's inputs from the request's observation, then
decides once, greedily. Answers leave out ``model`` (the engine adds it).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..env.config import EnvConfig
from ..models import StepInputs
from .batch_forward import BatchForward, Decision, pack_state, scores_and_probabilities
from .errors import ApiError, invalid
from .schemas import ActRequest
from .validation import client_observation, instruction_tokens, state_tokens

_VIEW = np.arange(36)
_VIEW_HEADING = (_VIEW % 12) * (np.pi / 6)
_VIEW_ELEVATION = (_VIEW // 12 - 1) * (np.pi / 6)


class RobotEpisodes:
    def __init__(self, forward: BatchForward, vocab, base_env: EnvConfig):
        self.forward, self.vocab, self.base_env = forward, vocab, base_env

    async def act_first(self, req: ActRequest, decide) -> tuple[dict, dict | None]:
        if req.scan is not None:
            raise invalid("scan", "not with an observation (client features run on the client's own graph)")
        tokens = instruction_tokens(self.vocab, req.instruction)
        pano, cands, feats = client_observation(req.observation, self.forward.policy.feature_dim)
        ms = req.max_steps or self.base_env.max_steps
        payload = {"k": "robot", "tok": tokens[tokens != 0].tolist(), "ms": ms, "a": 0, "ptr": 0, "hist": [0],
                   "nodes": [[req.viewpoint or "start", -1, 0, 0.0, 0.0]],
                   "nf": pano.mean(0).astype(np.float16).tobytes(), "pend": None, "rs": None}
        return await self._decide(req, payload, tokens, pano, cands, feats, None, decide)

    async def act_next(self, req: ActRequest, payload: dict, decide) -> tuple[dict, dict | None]:
        pano, cands, feats = client_observation(req.observation, self.forward.policy.feature_dim)
        try:
            tokens = state_tokens(self.vocab, payload["tok"])
            state = self.forward.unpack_state(payload.get("rs"), tokens)
            nodes, ptr, (target, h, e) = [list(n) for n in payload["nodes"]], int(payload["ptr"]), payload["pend"]
            nf = np.frombuffer(payload["nf"], dtype=np.float16).reshape(len(nodes), -1).astype(np.float32)
        except (KeyError, TypeError, ValueError, IndexError) as err:  # check_state has already refused these
            raise ApiError(422, "bad_state", f"state: unreadable ({err})", "state") from None
        # the tree rules of the env: a move to the pointer's parent or a child moves the pointer, else grows
        parent = nodes[ptr][1]
        kids = [k for k, n in enumerate(nodes) if n[1] == ptr and n[0] == target]
        if parent >= 0 and nodes[parent][0] == target:
            ptr = parent
        elif kids:
            ptr = kids[0]
        else:
            nodes.append([target, ptr, nodes[ptr][2] + 1, float(h), float(e)])
            nf = np.concatenate([nf, pano.mean(0, keepdims=True)])
            ptr = len(nodes) - 1
        payload = {**payload, "nodes": nodes, "ptr": ptr, "hist": payload["hist"] + [ptr],
                   "nf": nf.astype(np.float16).tobytes()}
        return await self._decide(req, payload, tokens, pano, cands, feats, state, decide)

    async def _decide(self, req, payload, tokens, pano, cands, feats, state, decide):
        D, K = self.forward.policy.feature_dim, len(cands)
        heading = float(req.heading or 0.0) % math.tau
        nodes, ptr = payload["nodes"], payload["ptr"]
        stop = 0 if self.base_env.candidate_order == "avast" else K
        order = [i for i in range(K + 1) if i != stop]  # action slot -> client candidate (STOP excluded)
        C, N = K + 1, len(nodes)
        cand_feat = np.zeros((C, D), np.float32)
        cand_angle = np.zeros((C, 4), np.float32)
        for j, slot in enumerate(order):
            c = cands[j]
            cand_feat[slot] = feats[j]
            cand_angle[slot] = [math.sin(c.heading), math.cos(c.heading), math.sin(c.elevation), math.cos(c.elevation)]
        nf = np.frombuffer(payload["nf"], dtype=np.float16).reshape(N, D).astype(np.float32)
        node_angle = np.array([[math.sin(n[3]), math.cos(n[3]), math.sin(n[4]), math.cos(n[4])] if n[1] >= 0
                               else [0.0] * 4 for n in nodes], np.float32)
        rel = _VIEW_HEADING - heading
        view_angle = np.stack([np.sin(rel), np.cos(rel), np.sin(_VIEW_ELEVATION), np.cos(_VIEW_ELEVATION)], -1)
        t = lambda a, dt=torch.float32: torch.as_tensor(np.asarray(a)).to(dt)[None]  # noqa: E731
        stop_mask = np.arange(C) == stop
        x = StepInputs(pano=t(pano), view_angle=t(view_angle), cand_feat=t(cand_feat), cand_angle=t(cand_angle),
                       cand_mask=t(np.ones(C, bool), torch.bool), stop_mask=t(stop_mask, torch.bool),
                       cand_node=t(np.full(C, ptr), torch.int64), node_feat=t(nf), node_angle=t(node_angle),
                       # the robot reports candidates from where it stands, facing its own heading: that is the
                       # frame of every node (``angle_frame="node"`` reads the agent frame here)
                       node_heading=t(np.tile([0.0, 1.0], (N, 1))),
                       tree_parent=t([n[1] for n in nodes], torch.int64), tree_depth=t([n[2] for n in nodes], torch.int64),
                       node_mask=t(np.ones(N, bool), torch.bool), pointer=t(ptr, torch.int64),
                       pose=t([math.sin(heading), math.cos(heading), 0.0, 1.0]),
                       key=t([0, payload["a"]], torch.int64), history=t(payload["hist"], torch.int64),
                       history_mask=t(np.ones(len(payload["hist"]), bool), torch.bool))
        res = await decide(Decision(x, tokens, state))
        scores, probs = scores_and_probabilities(res.logits)
        action = int(np.argmax(res.logits))
        out = []
        for i in range(C):
            j = order.index(i) if i != stop else None
            out.append({"index": i, "stop": i == stop, "viewpoint": None if j is None else cands[j].id, "via": None,
                        "score": scores[i], "probability": probs[i]})
        chosen = out[action]
        step = int(payload["a"])
        done = chosen["stop"] or step + 1 >= int(payload["ms"])
        answer = {"action": action, "stop": chosen["stop"], "candidate": chosen,
                  "walk": [] if chosen["stop"] else [chosen["viewpoint"]], "viewpoint": nodes[ptr][0],
                  "candidates": out, "probabilities": [c["probability"] for c in out], "step": step, "done": done}
        new = None
        if not done:
            c = cands[order.index(action)]
            new = {**payload, "a": step + 1, "rs": pack_state(res.state),
                   "pend": [c.id, (heading + c.heading) % math.tau, c.elevation]}
        return answer, new
