"""Model inputs gathered by id: the observation arrays of the env (ids only) become tensors here.

DESIGN principle 1: observations carry viewpoint ids and tree parents; features are looked up in a
FeatureStore that every process loads once (memory-mapped). ``InputBuilder`` maps the env's global
viewpoint indices to feature rows once, so a whole batch (mixed scans) is served by a few gathers.

``StepInputs`` holds one decision per row; its leading shape is (B,) when acting and (B, T) when
re-evaluating stored episodes (the same fields, stacked over time).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch

from ..data.features import FeatureStore
from ..env.world import World

OBS_FIELDS = ("viewpoint", "heading", "start_heading", "candidates", "candidate_from_node", "candidate_heading",
              "candidate_elevation", "action_mask", "stop_index", "pointer", "tree_size", "tree_parent",
              "tree_depth", "tree_viewpoint", "steps", "episode", "history", "history_len")


@dataclass
class StepInputs:
    """Tensors of one decision per row (leading dims ``*lead``):

    ``pano`` (*, 36, D) the current panorama; ``view_angle`` (*, 36, 4) sin/cos of each view's heading
    relative to the agent and its elevation; ``cand_feat`` (*, C, D) each candidate's view feature (seen
    from the node it leaves from), ``cand_angle`` (*, C, 4); ``cand_mask`` / ``stop_mask`` (*, C) bool;
    ``cand_node`` (*, C) the tree node each candidate leaves from (STOP: the pointer; pads: 0);
    ``node_feat`` (*, N, D) the mean panorama of each tree node's viewpoint; ``node_angle`` (*, N, 4) the
    turn of the move into each node (its heading relative to the move into the parent, or to the start
    heading), and its elevation; ``node_heading`` (*, N, 2) sin/cos of the heading each node was arrived at (the
    move into it; the root: the start heading) relative to the agent's current heading, the frame of
    ``angle_frame="node"`` models; ``tree_parent`` / ``tree_depth`` (*, N); ``node_mask`` (*, N) nodes that exist;
    ``pointer`` (*,); ``pose`` (*, 4) the agent's absolute heading / elevation (sin, cos); ``key`` (*, 2)
    (episode, step) for models that draw noise; ``history`` (*, H) the tree node stood on at each time
    step so far, in time order (backtracks included), with ``history_mask`` (*, H)."""

    pano: torch.Tensor
    view_angle: torch.Tensor
    cand_feat: torch.Tensor
    cand_angle: torch.Tensor
    cand_mask: torch.Tensor
    stop_mask: torch.Tensor
    cand_node: torch.Tensor
    node_feat: torch.Tensor
    node_angle: torch.Tensor
    node_heading: torch.Tensor
    tree_parent: torch.Tensor
    tree_depth: torch.Tensor
    node_mask: torch.Tensor
    pointer: torch.Tensor
    pose: torch.Tensor
    key: torch.Tensor
    history: torch.Tensor
    history_mask: torch.Tensor

    @property
    def lead(self) -> tuple[int, ...]:
        return tuple(self.pointer.shape)

    def map(self, fn) -> "StepInputs":
        return StepInputs(**{f.name: fn(getattr(self, f.name)) for f in fields(self)})

    def flatten(self) -> "StepInputs":
        """(B, T, ...) -> (B * T, ...)."""
        n = len(self.lead)
        return self.map(lambda t: t.reshape((-1,) + tuple(t.shape[n:])))

    def select(self, index) -> "StepInputs":
        return self.map(lambda t: t[index])

    NODE_FIELDS = ("node_feat", "node_angle", "node_heading", "tree_parent", "tree_depth", "node_mask")
    CAND_FIELDS = ("cand_feat", "cand_angle", "cand_mask", "stop_mask", "cand_node")
    HISTORY_FIELDS = ("history", "history_mask")

    def trim(self) -> "StepInputs":
        """The same rows, with the tree-node, candidate and history axes cut to the widest row's real entries
        (padding is at the end of each axis; nothing real is dropped). Rows of one size group re-evaluated
        together then cost what their own sizes cost, not the batch's widest row's."""
        keep = {}
        for names, mask in ((self.NODE_FIELDS, self.node_mask), (self.CAND_FIELDS, self.cand_mask),
                            (self.HISTORY_FIELDS, self.history_mask)):
            real = mask.any(dim=0).nonzero()
            width = int(real[-1]) + 1 if real.numel() else 1
            keep.update({name: width for name in names})
        return StepInputs(**{f.name: getattr(self, f.name)[:, : keep[f.name]] if f.name in keep
                             else getattr(self, f.name) for f in fields(self)})

    def to(self, device) -> "StepInputs":
        return self.map(lambda t: t.to(device))


def _sincos(heading: np.ndarray, elevation: np.ndarray) -> np.ndarray:
    return np.stack([np.sin(heading), np.cos(heading), np.sin(elevation), np.cos(elevation)], axis=-1).astype(np.float32)


class InputBuilder:
    """Turns env observations (ids) into :class:`StepInputs` using one FeatureStore."""

    def __init__(self, world: World, features: FeatureStore, zero_features: bool = False):
        """``zero_features``: every feature replaced by zeros (the vision ablation)."""
        self.world, self.features = world, features
        rows = np.full(world.num_viewpoints, -1, dtype=np.int64)
        for k, scan in enumerate(world.scans):
            rows[world.offset[k]:world.offset[k + 1]] = features.scan_rows(scan)
        missing = np.flatnonzero((rows < 0) & np.concatenate([s.included for s in world.scans]))
        if len(missing):
            g = int(missing[0])
            raise KeyError(f"{features.source}: no features for {world.scan_of(g).name}_{world.ids[g]}")
        self.rows = np.maximum(rows, 0)
        self.array = np.zeros(features.array.shape, np.float32) if zero_features else features.array
        self.pooled = np.asarray(self.array, dtype=np.float32).mean(axis=1)  # (rows, D) once
        view = np.arange(36)
        self._view_heading = (view % 12) * (np.pi / 6)
        self._view_elevation = (view // 12 - 1) * (np.pi / 6)

    @property
    def dim(self) -> int:
        return int(self.array.shape[2])

    def __call__(self, obs: dict) -> StepInputs:
        """Inputs of a batch of observations (arrays with any leading shape, e.g. (B,) or (B, T)). The
        candidate and tree-node axes are cut to the widest row of this batch (the env pads them to the
        config's maxima: 32 candidates, 2 + max_steps nodes), so the model attends over no padding columns
        that every row has; logits come back as wide as the widest row's candidates."""
        obs = trim_widths(obs)
        w = self.world
        vp = np.asarray(obs["viewpoint"])
        lead = vp.shape
        heading = np.asarray(obs["heading"], dtype=np.float64)
        cand = np.asarray(obs["candidates"])
        src = np.asarray(obs["candidate_from_node"])
        tvp = np.asarray(obs["tree_viewpoint"])
        parent = np.asarray(obs["tree_parent"])
        pointer = np.asarray(obs["pointer"])
        pano = self.array[self.rows[vp]]
        view_angle = _sincos(self._view_heading - heading[..., None], np.broadcast_to(self._view_elevation, lead + (36,)))
        valid = cand >= 0
        src_vp = np.take_along_axis(tvp, np.maximum(src, 0), axis=-1)
        # the view of each candidate's direction, seen from the node it leaves from
        nb = w.nbr[np.maximum(src_vp, 0)]  # (*, C, Dmax)
        slot = np.argmax(nb == cand[..., None], axis=-1)
        views = np.where(valid, w.nbr_view[np.maximum(src_vp, 0), slot], 0)
        cand_feat = self.array[self.rows[np.where(valid, src_vp, 0)], views]
        cand_feat = np.where(valid[..., None], cand_feat, 0.0).astype(np.float32)
        cand_angle = _sincos(np.asarray(obs["candidate_heading"]), np.asarray(obs["candidate_elevation"]))
        cand_angle = np.where(valid[..., None], cand_angle, 0.0)
        C = cand.shape[-1]
        stop = np.arange(C) == np.asarray(obs["stop_index"])[..., None]
        mask = np.asarray(obs["action_mask"]).astype(bool)
        cand_node = np.where(valid, src, np.where(stop, pointer[..., None], 0))
        node_mask = np.arange(tvp.shape[-1]) < np.asarray(obs["tree_size"])[..., None]
        node_vp = np.maximum(tvp, 0)
        node_feat = np.where(node_mask[..., None], self.pooled[self.rows[node_vp]], 0.0)
        # the move into each node as the turn it took: its heading relative to the move into the parent (for
        # the root's children, to the episode's start heading), and its elevation; the root: zeros. World
        # headings mean nothing across houses; turns are what instructions name ("turn left at the plant")
        par = np.maximum(parent, 0)
        par_vp = np.take_along_axis(tvp, par, axis=-1)
        d = w.positions[node_vp] - w.positions[np.maximum(par_vp, 0)]
        move_h = np.arctan2(d[..., 0], d[..., 1])
        move_e = np.arctan2(d[..., 2], np.hypot(d[..., 0], d[..., 1]))
        start = np.asarray(obs["start_heading"], dtype=np.float64)[..., None]
        came = np.where(np.take_along_axis(parent, par, axis=-1) >= 0, np.take_along_axis(move_h, par, axis=-1), start)
        node_angle = np.where((node_mask & (parent >= 0))[..., None], _sincos(move_h - came, move_e), 0.0)
        arrived = np.where(parent >= 0, move_h, start) - heading[..., None]
        node_heading = np.where(node_mask[..., None], np.stack([np.sin(arrived), np.cos(arrived)], axis=-1), 0.0)
        pose = _sincos(heading, np.zeros_like(heading))
        key = np.stack([np.asarray(obs["episode"]), np.asarray(obs["steps"])], axis=-1)
        hist = np.asarray(obs["history"])
        hist_mask = np.arange(hist.shape[-1]) < np.asarray(obs["history_len"])[..., None]
        width = max(1, int(hist_mask.sum(axis=-1).max()))  # trim the padding shared by the whole batch
        hist, hist_mask = hist[..., :width], hist_mask[..., :width]
        t = torch.from_numpy
        return StepInputs(
            pano=t(np.ascontiguousarray(pano, dtype=np.float32)), view_angle=t(view_angle),
            cand_feat=t(cand_feat), cand_angle=t(cand_angle.astype(np.float32)), cand_mask=t(mask),
            stop_mask=t(stop & mask), cand_node=t(cand_node.astype(np.int64)),
            node_feat=t(node_feat.astype(np.float32)), node_angle=t(node_angle.astype(np.float32)),
            node_heading=t(node_heading.astype(np.float32)),
            tree_parent=t(parent.astype(np.int64)), tree_depth=t(np.asarray(obs["tree_depth"]).astype(np.int64)),
            node_mask=t(node_mask), pointer=t(pointer.astype(np.int64)), pose=t(pose),
            key=t(key.astype(np.int64)), history=t(np.where(hist_mask, hist, 0).astype(np.int64)),
            history_mask=t(hist_mask),
        )


_CANDIDATE_AXIS = ("candidates", "candidate_from_node", "candidate_heading", "candidate_elevation", "action_mask")
_NODE_AXIS = ("tree_viewpoint", "tree_parent", "tree_depth")


def candidate_width(action_mask) -> int:
    """Candidate columns up to the last one any row of ``action_mask`` (*, C) may take (at least 1)."""
    mask = np.asarray(action_mask)
    cols = np.flatnonzero(mask.reshape(-1, mask.shape[-1]).any(axis=0))
    return int(cols[-1]) + 1 if len(cols) else 1


def trim_widths(obs: dict) -> dict:
    """``obs`` with its candidate axis cut after the last action any row may take and its tree-node axis
    after the largest tree (views: nothing is copied). Every index the observation holds (actions, STOP,
    candidate_from_node, pointer, parents) stays inside the cut."""
    mask = np.asarray(obs["action_mask"])
    if mask.size == 0:
        return obs
    cw = candidate_width(mask)
    nw = max(1, int(np.asarray(obs["tree_size"]).max()))
    if cw == mask.shape[-1] and nw == np.shape(obs["tree_viewpoint"])[-1]:
        return obs
    out = dict(obs)
    for k in _CANDIDATE_AXIS:
        out[k] = np.asarray(obs[k])[..., :cw]
    for k in _NODE_AXIS:
        out[k] = np.asarray(obs[k])[..., :nw]
    return out


def stack_observations(steps: list[dict]) -> dict:
    """Observations of consecutive steps (each (B, ...)) -> one dict of (B, T, ...) arrays."""
    return {k: np.stack([np.asarray(s[k]) for s in steps], axis=1) for k in OBS_FIELDS if k in steps[0]}
