"""Seconds per learner update (BC and REINFORCE) of a training config, with the Tree-Transformer's packed
re-evaluation in size groups beside the same in one group and beside the padded one, side by side in one run.

    python -m benchmarks.learner_speed [--config configs/r2r_tree_reinforce.yaml] [--threads 1] [--updates 8]
                                       [--set key=value ...] [--quick]

The learner re-evaluates a batch of stored episodes in one forward. A batch is padded to its longest
episode; the packed forward (``TreeTransformer.evaluate``) computes only the valid (episode, step) rows and
draws feature dropout only for non-zero features, the padded one (the forward it replaced, reproduced
here) computed every row of the (B, T) batch and ran ``F.dropout`` on the whole feature tensors.
The packed forward also sorts its rows by size into ``EVAL_GROUPS`` groups, each
trimmed to its own widest tree, candidate set and history (``StepInputs.trim``); "one group" is the packed
forward without that. For each algorithm the same episodes (the config's BC demonstrations, noise included,
for BC; episodes sampled from the initial policy for REINFORCE) are updated on with the three forwards in
turn; printed: the median seconds per update of each, their ratios, the share of valid rows, and the
rollout's seconds per batch for scale. The default config is the R2R one (it needs the R2R data:
``VLNDIST_R2R_DIR`` or ``../shared/data/r2r``); ``--config configs/quickstart.yaml`` runs it on the synthetic world.
``--quick``: configs/smoke.yaml's tiny model on the tiny synthetic world, 8 episodes, one timed update.
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import types
from contextlib import contextmanager
from pathlib import Path

import torch
import torch.nn.functional as F

import vlndist.models.tree_transformer as tt
from actors.rollout import RolloutWorker
from vlndist.algos.registry import algorithm

if __package__:
    from . import harness
else:  # python benchmarks/learner_speed.py: this folder, not the repository root, is on sys.path
    import harness


def padded_evaluate(self, language, inputs, valid):
    """The previous ``TreeTransformer.evaluate``: every row of the padded (B, T) batch."""
    B, T = inputs.lead
    out = self.act(language.repeat_steps(T), None, inputs.flatten())
    shape = lambda t: t.reshape((B, T) + tuple(t.shape[1:]))  # noqa: E731
    return tt.StepOutput(shape(out.logits), shape(out.value), shape(out.q1), shape(out.q2), None, {})


@contextmanager
def padded(policy):
    policy.evaluate = types.MethodType(padded_evaluate, policy)
    packed_dropout = tt.feature_dropout
    tt.feature_dropout = lambda f, p, training: F.dropout(f, p, training) if p else f
    try:
        yield
    finally:
        del policy.evaluate
        tt.feature_dropout = packed_dropout


@contextmanager
def groups(n: int):
    saved = tt.EVAL_GROUPS
    tt.EVAL_GROUPS = n
    try:
        yield
    finally:
        tt.EVAL_GROUPS = saved


def main(argv: list[str] | None = None) -> int:
    ap = harness.parser(__doc__)
    ap.add_argument("--config", default=str(harness.CONFIGS / "r2r_tree_reinforce.yaml"))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--updates", type=int, default=8, help="timed updates per algorithm and forward")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = harness.parse(ap, argv, quick={"config": "smoke.yaml", "updates": 1})
    quick = ["envs=8", "batch_episodes=8"] if args.quick else []
    # the run's set-up sets the config's torch_threads, so the thread count goes through the config
    config = harness.config(args.config, quick + args.overrides + [f"torch_threads={args.threads}"], quick=args.quick)
    if config.model != "tree_transformer":
        sys.exit(f"learner_speed: the config's model is {config.model}; this compares Tree-Transformer forwards")
    bc_beta = next((p.beta0 for p in config.phases if p.algo == "bc"), 1.0)  # the config's demonstration noise
    with tempfile.TemporaryDirectory() as tmp:
        setup = harness.setup(config, Path(tmp) / "run")
        worker = RolloutWorker(setup.worker_spec)  # the training's rollout worker: train split, shuffled
        worker.set_weights(setup.learner.weights(), setup.learner.version)
        print(f"config {Path(args.config).name}: {config.model}, {setup.env_config.action_space} space, "
              f"{config.batch_episodes} episodes per update, {torch.get_num_threads()} thread(s), "
              f"BC demonstrations at beta {bc_beta}")
        kinds = {"padded": lambda: padded(setup.policy), "packed, one group": lambda: groups(1),
                 f"packed, {tt.EVAL_GROUPS} size groups": lambda: groups(tt.EVAL_GROUPS)}
        rows = []
        for algo in ("bc", "reinforce"):
            beta = bc_beta if algo == "bc" else 1.0
            with harness.Stopwatch() as roll:
                episodes = worker.run(config.batch_episodes, algorithm(algo).rollout_mode, beta=beta)
            records = [e.record for e in episodes[: config.batch_episodes]]
            steps = [r.steps for r in records]
            share = sum(steps) / (len(steps) * max(steps))
            setup.learner.set_lr(1e-5)  # small steps: the policy (and so the cost) stays what it was
            times = {k: [] for k in kinds}
            for i in range(args.updates + 1):
                for kind, context in kinds.items():
                    with harness.Stopwatch() as sw, context():
                        setup.learner.update(records, algo)
                    if i:  # the first round warms up
                        times[kind].append(sw.seconds)
            a, b, c = (statistics.median(v) for v in times.values())
            rows.append([algo, f"{roll.seconds:.3f}", f"{share:.0%}", f"{a:.3f}", f"{b:.3f}", f"{c:.3f}", f"{a / b:.2f}x",
                         f"{b / c:.2f}x"])
        harness.print_table(["algorithm", "rollout s/batch", "valid rows", *(f"{k} s/update" for k in kinds),
                             "packed vs padded", "groups vs one group"], rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
