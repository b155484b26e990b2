"""Re-simulation: the observations of stored episodes, rebuilt from their ids.

The environment is deterministic given an episode and its actions (forced errors aside, which training
never uses), so a stored step needs only its action: the learner replays the actions through a BatchEnv
and gets back exactly the observations the actor saw (tree, candidates, headings), at a small fraction of
the model's cost. Every rebuilt trajectory is checked against the stored viewpoints.
"""

from __future__ import annotations

import numpy as np

from .batch import BatchEnv


class Resimulator:
    """Rebuilds (B, T) observation arrays for up to ``env.B`` episodes at a time; ``env`` must have been
    made with ``autoreset=False`` over the same episode list the actors used."""

    def __init__(self, env: BatchEnv):
        if env.autoreset:
            raise ValueError("the re-simulation env must be made with autoreset=False")
        self.env = env

    def observations(self, episodes, actions: list[np.ndarray], viewpoints: list[np.ndarray] | None = None):
        """(obs dict of (n, T) arrays, valid (n, T) bool) for ``n`` episodes (indices into the env's
        episode list) and their action sequences; T is the longest episode."""
        env = self.env
        n = len(episodes)
        if n > env.B:
            raise ValueError(f"{n} episodes do not fit a re-simulation env of batch size {env.B}")
        lengths = np.array([len(a) for a in actions])
        T = int(lengths.max()) if n else 0
        slots = np.arange(n)
        fill = np.setdiff1d(np.arange(env.B), slots)
        eps = np.concatenate([np.asarray(episodes, dtype=np.int64), np.full(len(fill), int(episodes[0]) if n else 0)])
        obs = env.start_episodes(np.arange(env.B), eps)
        steps = []
        acts = np.zeros((env.B, T), dtype=np.int64)
        for i, a in enumerate(actions):
            acts[i, : len(a)] = a
        for t in range(T):
            steps.append({k: v[:n] for k, v in obs.items()})
            live = np.zeros(env.B, dtype=bool)
            live[:n] = t < lengths
            a = np.where(live, acts[:, t], obs["stop_index"])
            if viewpoints is not None:
                for i in np.flatnonzero(live[:n]):
                    want = viewpoints[i][t]
                    got = env.world.vp_local[obs["viewpoint"][i]]
                    if want != got:
                        raise ValueError(f"re-simulation diverged: episode {int(episodes[i])} step {t} is at "
                                         f"viewpoint {got}, the record says {want}")
            obs, _, _, _ = env.step(a, noop=~live)
        stacked = {k: np.stack([s[k] for s in steps], axis=1) for k in steps[0]} if steps else {}
        valid = np.arange(T)[None, :] < lengths[:, None]
        return stacked, valid
