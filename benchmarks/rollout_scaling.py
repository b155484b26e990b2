"""Collection throughput of rollout workers: local mode, Ray with 1 and 2 workers, the learner beside them,
and RLlib PPO as the peer.

    python -m benchmarks.rollout_scaling [--rounds 3] [--fragments 25] [--warmup 2] [--learner-seconds 15]
                                         [--rllib auto|yes|no] [--rllib-steps 1000] [--quick]

Part 1, the Tree-Transformer acting (the size of ``configs/quickstart.yaml``: hidden 64, 4 heads, 1 language
and 2 cross layers, ffn 128, objects features D = 128, tree action space, k = 5, 15 decisions; set up by
``learner.setup.prepare_run`` as a training is), on the default synthetic world (split ``train``), B = 32 envs
per worker, ``mode="sample"``, one torch thread per worker, the learner idle (weights published once):

- local: one :class:`RolloutWorker` in this process (torch threads 1), ``run(F)`` called back to back;
- Ray, 1 and 2 workers: ``actors.remote.make_rollout_actor`` (the actor the distributed driver uses, 1 CPU
  and 1 torch thread each) under ``ray.init(num_cpus=2)``; after ``--warmup`` fragments per worker (the
  actor's start-up, feature cache, first weights fetch) every worker starts at once and delivers
  ``--fragments`` fragments of F = 16 finished episodes, one call in flight per worker, results taken with
  ``ray.wait`` as they come. steps/s = env steps in the timed fragments / (last arrival - start): a worker
  that finishes first idles until the last, so this is a lower bound. ``--rounds`` rounds alternate local,
  Ray 1 worker (the first of the two actors) and Ray 2 workers; ratios are medians of rounds adjacent in
  time, as other processes on a shared machine slow some rounds down.

One env step is one decision of one env slot (a batch step of B envs counts B). Then the learner:
``learner.Learner`` doing REINFORCE updates (32 episodes, the ``sample`` mode's algorithm; no weight
average) in the driver with 1 torch thread, (a) alone and (b) while 2 actors collect; in (b) each update
publishes its weights with one ``ray.put`` and every new fragment request carries the newest version (the
workers fetch new weights by reference, as in ``learner/distributed.py``); between updates each worker's
queue of ``collect`` calls is topped up so the workers never wait for the learner, and the learner trains on
the newest 32 episodes it holds without waiting for fresh ones, so (b) gives its rate under the workers' CPU
contention.

Part 2, the peer (``--rllib``; ``auto``: when ``ray.rllib`` imports, else a skip message). RLlib is not a
vlndist dependency: ``pip install "ray[rllib]==$(python -c 'import ray;print(ray.__version__)')"``.
RLlib PPO, new API stack, its default model (``DefaultModelConfig``: two [256, 256] tanh MLPs, policy
and value, over the observation flattened by RLlib's ``FlattenObservations`` connector, which it needs for
a Dict space) on ``vlndist/GraphNav-v0`` with ``features="objects"`` (D = 256: every observation carries
the panorama (36, 256) and the candidate features (32, 384)), the same tree action space; 1 env per env
runner (the default), 1 and 2 env runners (1 CPU each). What is timed is the sampling of
``PPO.training_step``: ``synchronous_parallel_sample(worker_set=algo.env_runner_group, max_env_steps=S)``
after one untimed round. Against it: vlndist rollout workers (the same actor class, B = 32, F = 16) driving
a two-layer MLP of the same size ([256, 256] tanh, logits and value heads) over the same arrays (the
panorama, the candidate features and angles, the instruction ids, tree parents and depths, the mask; padded
to the env's widths, as the Gymnasium observation is), features gathered by id in the worker from the same
``objects`` store (D = 256).

Also printed, to split the gap: vlndist with B = 1 (no batching) and with fragments of 1 episode (many
small messages), the Gymnasium env alone with and without ``features=`` (building arrays per step), and
the bytes per env step that each system sends back to the driver.

``--quick``: the tiny synthetic world, B = 4, fragments of 2 episodes, a few fragments per measurement, one
round, a second of learner, RLlib left out (its build alone takes longer than the whole quick run).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy / torch: one thread per process
os.environ.setdefault("RAY_DEDUP_LOGS", "0")

import math  # noqa: E402
import statistics  # noqa: E402
import pickle  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch import nn  # noqa: E402

from actors.remote import RolloutActor, make_rollout_actor  # noqa: E402
from actors.rollout import RolloutWorker, WorkerSpec  # noqa: E402
from learner.learner import Learner  # noqa: E402
from vlndist.models import Language, Policy, StepOutput, build_policy  # noqa: E402
from vlndist.models.core import masked_logits  # noqa: E402

if __package__:
    from . import harness  # noqa: E402
else:  # python benchmarks/rollout_scaling.py: this folder, not the repository root, is on sys.path
    import harness  # noqa: E402

SPLIT = "train"
ENV_OPTIONS = {"action_space": "tree", "tree_k": 5, "reward": "tree_ndtw", "max_steps": 15}
ANGLE_TILE = 32  # geometry.angle_feature: the 4 angles tiled to 128, as the Gymnasium env's candidate features


# --- part 2: the small policy (a two-layer MLP over the observation arrays) ----------------------------------
@dataclass
class MLPConfig:
    hidden: int = 256
    candidates: int = 32
    nodes: int = 17
    words: int = 80


class MLPPolicy(Policy):
    """RLlib's default model, as a vlndist Policy: [256, 256] tanh over the flattened arrays of one
    observation (the panorama, each candidate's feature and tiled angles, the mask, the instruction ids,
    tree parents / depths, pointer, pose), linear logits (masked) and value heads. Stateless; the
    "language" is the instruction ids themselves (kept by the worker's per-slot cache).

    The InputBuilder cuts the candidate and tree-node axes to the widest row of each batch; an MLP's input
    layer has fixed widths, so :meth:`act` pads them back to ``candidates`` and ``nodes`` (what the
    Gymnasium env's fixed-size observation holds) and returns logits as wide as the inputs' candidates."""

    name = "bench_mlp"

    def __init__(self, config: MLPConfig, vocab_size: int, feature_dim: int):
        super().__init__(config, vocab_size, feature_dim)
        c, D = config, feature_dim
        self.inputs = 36 * D + c.candidates * (D + 4 * ANGLE_TILE + 1) + c.words + 4 + 2 * c.nodes + 1
        self.trunk = nn.Sequential(nn.Linear(self.inputs, c.hidden), nn.Tanh(), nn.Linear(c.hidden, c.hidden), nn.Tanh())
        self.logits = nn.Linear(c.hidden, c.candidates)
        self.value = nn.Linear(c.hidden, 1)

    def encode_language(self, tokens: torch.Tensor, lengths: torch.Tensor) -> Language:
        n, L = tokens.shape
        ids = torch.nn.functional.pad(tokens.float(), (0, max(0, self.config.words - L)))[:, : self.config.words]
        mask = torch.arange(L)[None, :] < lengths[:, None]
        return Language(tokens=torch.zeros(n, L, 1), mask=mask, summary=ids)

    def act(self, language: Language, state, x, only_logits: bool = False) -> StepOutput:
        c = self.config
        B, C = x.cand_mask.shape
        if C > c.candidates or x.tree_parent.shape[1] > c.nodes:
            raise ValueError(f"bench_mlp: inputs of {C} candidates / {x.tree_parent.shape[1]} tree nodes, the MLP "
                             f"takes at most {c.candidates} / {c.nodes}")

        def wide(t, n):  # the axis after the batch padded with zeros to n
            return nn.functional.pad(t, (0, 0) * (t.dim() - 2) + (0, n - t.shape[1]))

        flat = torch.cat([x.pano.reshape(B, -1), wide(x.cand_feat, c.candidates).reshape(B, -1),
                          wide(x.cand_angle, c.candidates).repeat(1, 1, ANGLE_TILE).reshape(B, -1),
                          wide(x.cand_mask.float(), c.candidates), language.summary, x.pose,
                          wide(x.tree_parent.float(), c.nodes), wide(x.tree_depth.float(), c.nodes),
                          x.pointer.float()[:, None]], dim=1)
        h = self.trunk(flat)
        logits = masked_logits(self.logits(h)[:, :C], x.cand_mask)
        if only_logits:
            return StepOutput(logits, None, None, None, None, {})
        zeros = torch.zeros(B, C)
        return StepOutput(logits, self.value(h).squeeze(-1), zeros, zeros, None, {})


def register_mlp() -> None:
    import vlndist.models as models

    models.MODELS["bench_mlp"] = (MLPPolicy, MLPConfig)


class MLPRolloutActor(RolloutActor):
    """The project's rollout actor, with the benchmark's MLP registered in its process first."""

    def __init__(self, spec: WorkerSpec, threads: int = 1, data: tuple | None = None):
        register_mlp()
        super().__init__(spec, threads, data)


# --- measuring --------------------------------------------------------------------------------------------
loadavg = harness.loadavg


def fmt(x: float) -> str:
    return f"{x:,.0f}"


def local_rate(worker: RolloutWorker, warmup: int, fragments: int, F: int) -> dict:
    for _ in range(warmup):
        worker.run(F, "sample")
    steps0, t0 = worker.steps_done, time.perf_counter()
    for _ in range(fragments):
        worker.run(F, "sample")
    dt = time.perf_counter() - t0
    return {"steps": worker.steps_done - steps0, "seconds": dt, "rate": (worker.steps_done - steps0) / dt}


def ray_rate(ray, actors: list, warmup: int, fragments: int, F: int, version: int, ref, keep: list | None = None) -> dict:
    """Warm-up fragments, then every worker starts at once and delivers ``fragments`` fragments (one call in
    flight per worker, ray.wait as they come)."""
    n = len(actors)

    def call(i):
        return actors[i].collect.remote(F, "sample", 0.0, 0, version, [ref])

    done = [0] * n
    inflight = {call(i): i for i in range(n)}
    while inflight:  # warm-up: each worker delivers `warmup` fragments, then all are idle
        ready, _ = ray.wait(list(inflight), num_returns=1)
        i = inflight.pop(ready[0])
        ray.get(ready[0])
        done[i] += 1
        if done[i] < warmup:
            inflight[call(i)] = i
    done = [0] * n
    steps, episodes, busy = 0, 0, [0.0] * n
    t0 = time.perf_counter()
    inflight = {call(i): i for i in range(n)}
    while inflight:
        ready, _ = ray.wait(list(inflight), num_returns=1)
        i = inflight.pop(ready[0])
        frag = ray.get(ready[0])
        done[i] += 1
        steps += frag.steps
        episodes += len(frag.records)
        busy[i] += frag.seconds
        if keep is not None:
            keep.append(frag)
        if done[i] < fragments:
            inflight[call(i)] = i
    dt = time.perf_counter() - t0
    return {"steps": steps, "episodes": episodes, "seconds": dt, "rate": steps / dt, "busy": [b / dt for b in busy]}


def fragment_bytes(frags: list) -> float:
    """Bytes per env step of the fragments as Ray serialises them (pickle 5 of the Fragment objects)."""
    return sum(len(pickle.dumps(f, protocol=5)) for f in frags) / max(1, sum(f.steps for f in frags))


def learner_phase(ray, actors, learner: Learner, records: list, seconds: float, F: int, batch: int) -> dict:
    """REINFORCE updates in the driver while the actors collect; weights published (one ray.put) after every
    update and sent with every new request (the workers fetch a new version by reference). Between two
    updates the driver takes the fragments that arrived and tops every worker's queue of ``collect`` calls
    up to the number of fragments a worker makes during one update (+1), so the workers do not wait for the
    learner; the learner trains on the newest ``batch`` episodes it holds and does not wait for them either."""
    n = len(actors)
    version, ref = learner.version, ray.put(learner.weights())
    inflight, queued = {}, [0] * n

    def top_up(depth):
        for i in range(n):
            while queued[i] < depth:
                inflight[actors[i].collect.remote(F, "sample", 0.0, 0, version, [ref])] = i
                queued[i] += 1

    held, frag_s, lags = list(records[-batch:]), [0.1], []
    steps = episodes = updates = 0
    depth = 2
    top_up(depth)
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        ready, _ = ray.wait(list(inflight), num_returns=len(inflight), timeout=0)
        for r in ready:
            i = inflight.pop(r)
            queued[i] -= 1
            frag = ray.get(r)
            steps += frag.steps
            episodes += len(frag.records)
            frag_s.append(frag.seconds)
            lags.append(version - frag.version)
            held = (held + frag.records)[-batch:]
        tu = time.perf_counter()
        learner.update(held, "reinforce")
        version, ref = learner.version, ray.put(learner.weights())
        updates += 1
        tu = time.perf_counter() - tu
        depth = min(64, 1 + math.ceil(tu / max(1e-3, statistics.median(frag_s[-16:]))))
        top_up(depth)
    dt = time.perf_counter() - t0
    ray.wait(list(inflight), num_returns=len(inflight))  # the queued calls end before the next phase
    return {"updates": updates, "seconds": dt, "rate": updates / dt, "collect": steps / dt,
            "episodes_per_s": episodes / dt, "lag": float(np.mean(lags)) if lags else 0.0, "depth": depth}


def learner_alone(learner: Learner, records: list, seconds: float, batch: int) -> float:
    held = records[-batch:]
    learner.update(held, "reinforce")
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        learner.update(held, "reinforce")
        n += 1
    return n / (time.perf_counter() - t0)


# --- part 2 helpers ----------------------------------------------------------------------------------------
def gym_step_rate(data_dir: Path, features: str | None, seconds: float) -> float:
    """Env steps/s of the Gymnasium env (B = 1, uniform random valid actions), in this process."""
    from vlndist.env.gym_env import GraphNavEnv

    env = GraphNavEnv(data_dir, split=SPLIT, features=features, **ENV_OPTIONS)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        valid = np.flatnonzero(obs["action_mask"])
        obs, _, term, trunc, _ = env.step(int(rng.choice(valid)))
        n += 1
        if term or trunc:
            obs, _ = env.reset()
    return n / (time.perf_counter() - t0)


def rllib_rate(ray, data_dir: Path, runners: int, steps: int, features: str | None = "objects") -> dict:
    import gymnasium as gym
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.connectors.env_to_module import FlattenObservations
    from ray.rllib.execution.rollout_ops import synchronous_parallel_sample
    from ray.tune.registry import register_env

    def make_env(ctx):
        import vlndist  # noqa: F401  (registers vlndist/GraphNav-v0 in the env runner's process)

        return gym.make("vlndist/GraphNav-v0", **dict(ctx))

    register_env("vlndist-graphnav", make_env)
    config = (PPOConfig()
              .environment("vlndist-graphnav",
                           env_config={"data_dir": str(data_dir), "split": SPLIT, "features": features, **ENV_OPTIONS})
              .env_runners(num_env_runners=runners, num_envs_per_env_runner=1, num_cpus_per_env_runner=1,
                           env_to_module_connector=lambda env, spaces=None, device=None: FlattenObservations())
              .training(train_batch_size_per_learner=steps)
              .learners(num_learners=0)
              .debugging(log_level="ERROR"))
    t = time.perf_counter()
    algo = config.build_algo()
    build = time.perf_counter() - t
    try:
        def sample():
            eps, _ = synchronous_parallel_sample(worker_set=algo.env_runner_group, max_env_steps=steps,
                                                 sample_timeout_s=600, _uses_new_env_runners=True,
                                                 _return_metrics=True)
            return eps

        sample()  # warm-up round (untimed)
        t0 = time.perf_counter()
        eps = sample()
        dt = time.perf_counter() - t0
        n = sum(len(e) for e in eps)
        nbytes = len(pickle.dumps(eps, protocol=5)) / max(1, n)
        module = algo.get_module()
        params = sum(p.numel() for p in module.parameters())
        obs_dim = int(np.prod(module.observation_space.shape)) if module.observation_space is not None else -1
        return {"steps": n, "seconds": dt, "rate": n / dt, "bytes": nbytes, "build": build, "params": params,
                "obs_dim": obs_dim, "fragment": algo.config.get_rollout_fragment_length(1)}
    finally:
        algo.stop()


QUICK = {"fragments": 2, "rounds": 1, "warmup": 1, "fragment_episodes": 2, "envs": 4, "learner_seconds": 1.0,
         "mlp_fragments": 2, "single_fragments": 3, "gym_seconds": 0.2, "rllib": "no"}


def main(argv: list[str] | None = None) -> int:
    p = harness.parser(__doc__)
    p.add_argument("--fragments", type=int, default=25, help="timed fragments per worker (Tree-Transformer)")
    p.add_argument("--rounds", type=int, default=3, help="rounds of local / Ray 1 / Ray 2 (Tree-Transformer)")
    p.add_argument("--warmup", type=int, default=2, help="untimed fragments per worker first")
    p.add_argument("--fragment-episodes", type=int, default=16, help="F: finished episodes per fragment")
    p.add_argument("--envs", type=int, default=32, help="B: envs per worker")
    p.add_argument("--learner-seconds", type=float, default=15.0)
    p.add_argument("--mlp-fragments", type=int, default=40, help="timed fragments per worker (MLP, part 2)")
    p.add_argument("--single-fragments", type=int, default=150, help="timed fragments of 1 episode (MLP, part 2)")
    p.add_argument("--gym-seconds", type=float, default=2.0, help="seconds per Gymnasium env measurement")
    p.add_argument("--rllib", choices=("auto", "yes", "no"), default="auto")
    p.add_argument("--rllib-steps", type=int, default=1000, help="env steps per timed RLlib sampling round")
    p.add_argument("--skip-part1", action="store_true")
    p.add_argument("--skip-part2", action="store_true")
    args = harness.parse(p, argv, quick=QUICK)
    F, B = args.fragment_episodes, args.envs

    torch.set_num_threads(1)
    # the quickstart's model on the default synthetic world (the tiny one with --quick), the env of ENV_OPTIONS;
    # the learner without the quickstart's weight average, as this benchmark measured it from the start
    world = ["batch_episodes=8"] if args.quick else ["synthetic={}"]
    qs = harness.config("quickstart.yaml", world + [f"env={ENV_OPTIONS}", "torch_threads=1", "weight_average=0"],
                        quick=args.quick)
    with tempfile.TemporaryDirectory(prefix="vlndist-rollout-scaling-") as tmp:
        setup = harness.setup(qs, Path(tmp) / "run")
        torch.set_num_threads(1)
        data, data_dir = setup.data, setup.data_dir
        print(f"data: {data_dir} (split {SPLIT}: {len(data.episodes(SPLIT))} episodes); {os.cpu_count()} cores, "
              f"{harness.usable_cores()} usable; torch {torch.__version__}, 1 intra-op thread per process")
        print(f"B = {B} envs per worker, F = {F} finished episodes per fragment, mode=sample; "
              f"env {ENV_OPTIONS}; load average at the start {loadavg()}", flush=True)
        with harness.ray_session(num_cpus=2) as ray:
            try:
                if not args.skip_part1:
                    part1(ray, args, qs, setup)
                if not args.skip_part2:
                    part2(ray, args, qs, setup)
            finally:
                print(f"\nload average at the end {loadavg()} (other processes on the machine show here)")
    return 0


def part1(ray, args, qs, setup) -> dict:
    F, B = args.fragment_episodes, args.envs
    learner = setup.learner
    weights = learner.weights()
    params = sum(p.numel() for p in setup.policy.parameters())
    print(f"\n# Part 1: Tree-Transformer {qs.model_config} ({params:,} parameters), objects D = {setup.features.dim}",
          flush=True)

    def spec(i):  # the training's worker spec (shuffled train split), B envs, worker i's seed
        return setup.worker_spec.replace(split=SPLIT, batch_size=B, seed=qs.seed + i, worker_id=i)

    worker = RolloutWorker(spec(0))
    worker.set_weights(weights, 0)
    ref = ray.put(weights)
    data = (str(setup.data_dir), qs.data_spec)  # as the distributed driver passes it
    two = [make_rollout_actor(spec(i), cpus=1, threads=1, data=data) for i in range(2)]
    # rounds alternate local, Ray 1 worker (the first actor), Ray 2 workers: the ratios pair runs adjacent in
    # time (other processes on a shared machine slow some runs down)
    runs = {"local": [], 1: [], 2: []}
    for k in range(args.rounds):
        runs["local"].append(local_rate(worker, args.warmup, args.fragments, F))
        runs[1].append(ray_rate(ray, two[:1], args.warmup, args.fragments, F, 0, ref))
        runs[2].append(ray_rate(ray, two, args.warmup, args.fragments, F, 0, ref))
        print(f"  round {k + 1}: local {fmt(runs['local'][-1]['rate'])}, Ray 1 worker {fmt(runs[1][-1]['rate'])}, "
              f"Ray 2 workers {fmt(runs[2][-1]['rate'])} env steps/s ({runs[2][-1]['steps']:,} steps in "
              f"{runs[2][-1]['seconds']:.1f} s; workers busy {', '.join(f'{b:.0%}' for b in runs[2][-1]['busy'])})",
              flush=True)
    records = [e.record for e in worker.run(2 * qs.batch_episodes, "sample")]
    del worker

    # the learner (the run's, from prepare_run): alone, then while the 2 actors collect
    alone = learner_alone(learner, records, args.learner_seconds / 2, qs.batch_episodes)
    print(f"  learner alone: {alone:.2f} updates/s", flush=True)
    busy = learner_phase(ray, two, learner, records, args.learner_seconds, F, qs.batch_episodes)
    print(f"  learner while 2 workers collect: {busy['rate']:.2f} updates/s, workers {fmt(busy['collect'])} "
          f"env steps/s", flush=True)
    for a in two:
        ray.kill(a)

    best = {m: max(r["rate"] for r in runs[m]) for m in runs}
    med = {m: statistics.median(r["rate"] for r in runs[m]) for m in runs}
    p1 = statistics.median(a["rate"] / b["rate"] for a, b in zip(runs[1], runs["local"]))
    p2 = statistics.median(a["rate"] / b["rate"] for a, b in zip(runs[2], runs[1]))
    print(f"\n## Collection throughput, Tree-Transformer acting (B = {B}, F = {F}; {args.rounds} rounds of "
          f"{args.fragments} timed fragments per worker after {args.warmup} warm-up; 1 torch thread per worker; "
          "learner idle)\n")
    print("| mode | workers | env steps/s (best round) | median round | ratio (median of paired rounds) | target |")
    print("|---|---|---|---|---|---|")
    print(f"| local (in-process RolloutWorker) | 1 | {fmt(best['local'])} | {fmt(med['local'])} | 1.00x local | |")
    print(f"| Ray | 1 | {fmt(best[1])} | {fmt(med[1])} | {p1:.2f}x local | >= 0.85x local: "
          f"{'met' if p1 >= 0.85 else 'NOT met'} |")
    print(f"| Ray | 2 | {fmt(best[2])} | {fmt(med[2])} | {p2:.2f}x 1 worker | >= 1.6x 1 worker: "
          f"{'met' if p2 >= 1.6 else 'NOT met'} |")
    print(f"\nratios of the best rounds: Ray 1 worker {best[1] / best['local']:.2f}x local, "
          f"2 workers {best[2] / best[1]:.2f}x 1 worker")
    per_ep = sum(r["steps"] for r in runs[1]) / sum(r["episodes"] for r in runs[1])
    wbytes = sum(v.numel() * v.element_size() for v in weights.values())
    print(f"env steps per finished episode (Ray 1 worker runs): {per_ep:.1f}; one weights "
          f"version (ray.put once, fetched by every worker) {wbytes / 1e6:.2f} MB")
    print(f"\n## Learner (REINFORCE, {qs.batch_episodes} episodes per update, 1 torch thread, in the driver)\n")
    print("| learner | updates/s | episodes trained on / s | workers' env steps/s meanwhile | episodes collected / s "
          "| mean policy lag of the fragments |")
    print("|---|---|---|---|---|---|")
    b = qs.batch_episodes
    print(f"| alone (workers idle) | {alone:.2f} | {alone * b:.1f} | - | - | - |")
    print(f"| while 2 workers collect | {busy['rate']:.2f} | {busy['rate'] * b:.1f} | {fmt(busy['collect'])} | "
          f"{busy['episodes_per_s']:.1f} | {busy['lag']:.2f} versions |")
    print(f"\n(queue of collect calls per worker at the end: {busy['depth']}; {busy['updates']} updates in "
          f"{busy['seconds']:.1f} s)")
    return {"runs": runs, "learner": (alone, busy)}


def part2(ray, args, qs, setup) -> None:
    F, B = args.fragment_episodes, args.envs
    data_dir, vocab, env_config = setup.data_dir, setup.vocab, setup.worker_spec.env_config
    print(f"\n# Part 2: RLlib PPO (default model) vs vlndist workers driving a [256, 256] MLP, objects D = 256",
          flush=True)
    register_mlp()
    C = env_config.candidates
    mcfg = {"candidates": C, "nodes": 2 + env_config.max_steps, "words": vocab.max_length}
    torch.manual_seed(0)
    probe = build_policy("bench_mlp", mcfg, len(vocab), 256)
    mlp_params = sum(p.numel() for p in probe.parameters())
    print(f"  vlndist MLP: {probe.inputs:,} inputs, {mlp_params:,} parameters", flush=True)

    def spec(i, batch):  # the objects store at its default size (D = 256), as the Gymnasium env reads it
        return WorkerSpec(str(data_dir), SPLIT, batch, env_config, "bench_mlp", mcfg, vocab, {}, seed=i, worker_id=i)

    ref = ray.put({k: v.detach().clone() for k, v in probe.state_dict().items()})
    cls = ray.remote(MLPRolloutActor)
    vl: dict = {"1": [], "2": []}
    kept: list = []
    pair = [cls.options(num_cpus=1).remote(spec(i, B), 1) for i in range(2)]
    for k in range(args.rounds):
        vl["1"].append(ray_rate(ray, pair[:1], args.warmup, args.mlp_fragments, F, 0, ref, keep=kept if k == 0 else None))
        vl["2"].append(ray_rate(ray, pair, args.warmup, args.mlp_fragments, F, 0, ref))
        print(f"  round {k + 1}: vlndist MLP, 1 worker {fmt(vl['1'][-1]['rate'])}, 2 workers {fmt(vl['2'][-1]['rate'])} "
              f"env steps/s", flush=True)
    vl["1, F = 1"] = [ray_rate(ray, pair[:1], args.warmup, args.single_fragments, 1, 0, ref)]
    for a in pair:
        ray.kill(a)
    single = [cls.options(num_cpus=1).remote(spec(0, 1), 1)]
    vl["1, B = 1"] = [ray_rate(ray, single, args.warmup, max(3, args.mlp_fragments // 8), F, 0, ref)]
    ray.kill(single[0])
    vl = {k: statistics.median(r["rate"] for r in v) for k, v in vl.items()}
    print(f"  vlndist MLP, 1 worker, F = 1: {fmt(vl['1, F = 1'])}; B = 1: {fmt(vl['1, B = 1'])} env steps/s", flush=True)
    vl_bytes = fragment_bytes(kept)

    gym_arrays = gym_step_rate(data_dir, "objects", args.gym_seconds)
    gym_ids = gym_step_rate(data_dir, None, args.gym_seconds)
    print(f"  Gymnasium env in-process: {fmt(gym_arrays)} steps/s with features='objects', {fmt(gym_ids)} without",
          flush=True)

    want = args.rllib
    rl = {}
    if args.quick and want == "no":
        print("\nRLlib part SKIPPED in --quick (building PPO alone takes longer than the whole quick run)")
    if want != "no":
        try:
            import ray.rllib  # noqa: F401
        except ImportError as e:
            if want == "yes":
                raise
            print(f"\nRLlib part SKIPPED: ray.rllib is not importable ({e}). Install it with\n"
                  f"  pip install \"ray[rllib]=={ray.__version__}\"\nand run again (RLlib is not a vlndist dependency).")
            want = "no"
    if want != "no":
        for n in (1, 2):
            rl[n] = rllib_rate(ray, data_dir, n, args.rllib_steps)
            print(f"  RLlib PPO, {n} env runner(s): {fmt(rl[n]['rate'])} env steps/s ({rl[n]['steps']:,} steps in "
                  f"{rl[n]['seconds']:.1f} s; build {rl[n]['build']:.0f} s; model {rl[n]['params']:,} parameters, "
                  f"{rl[n]['obs_dim']:,} inputs; fragment {rl[n]['fragment']} steps per runner)", flush=True)
        rl["ids"] = rllib_rate(ray, data_dir, 1, args.rllib_steps, features=None)
        print(f"  RLlib PPO, 1 env runner, no features (ids only): {fmt(rl['ids']['rate'])} env steps/s (model "
              f"{rl['ids']['params']:,} parameters, {rl['ids']['obs_dim']:,} inputs)", flush=True)

    print(f"\n## Peer comparison: env steps collected per second (objects features D = 256, tree space; vlndist: "
          f"median of {args.rounds} rounds of {args.mlp_fragments} fragments per worker)\n")
    print("| system | workers | policy | env steps/s | vlndist / RLlib | target |")
    print("|---|---|---|---|---|---|")
    for n in (1, 2):
        v = vl[str(n)]
        if n in rl:
            print(f"| RLlib PPO (1 env per runner, synchronous sample) | {n} | default [256, 256] tanh, "
                  f"{rl[n]['params']:,} params | {fmt(rl[n]['rate'])} | | |")
            ratio = v / rl[n]["rate"]
            print(f"| vlndist rollout workers (B = {B}, F = {F}) | {n} | MLP [256, 256] tanh, {mlp_params:,} params | "
                  f"{fmt(v)} | {ratio:.1f}x | >= 10x: {'met' if ratio >= 10 else 'NOT met'} |")
        else:
            print(f"| vlndist rollout workers (B = {B}, F = {F}) | {n} | MLP [256, 256] tanh, {mlp_params:,} params | "
                  f"{fmt(v)} | (RLlib skipped) | |")
    print("\n## Where the gap comes from (same MLP unless said)\n")
    print("| variant | env steps/s | vs vlndist 1 worker |")
    print("|---|---|---|")
    base = vl["1"]
    for label, text in (("1", f"vlndist, 1 worker, B = {B}, F = {F}"), ("1, B = 1", "vlndist, 1 worker, B = 1 (no batching)"),
                        ("1, F = 1", f"vlndist, 1 worker, B = {B}, F = 1 episode (a message per batch step or two)")):
        print(f"| {text} | {fmt(vl[label])} | {vl[label] / base:.2f}x |")
    print(f"| Gymnasium env alone, features='objects' (arrays built per step, no policy) | {fmt(gym_arrays)} | "
          f"{gym_arrays / base:.2f}x |")
    print(f"| Gymnasium env alone, no features (ids only, no policy) | {fmt(gym_ids)} | {gym_ids / base:.2f}x |")
    if 1 in rl:
        print(f"| RLlib PPO, 1 env runner, features='objects' | {fmt(rl[1]['rate'])} | {rl[1]['rate'] / base:.2f}x |")
        print(f"| RLlib PPO, 1 env runner, no features (ids only; default model over {rl['ids']['obs_dim']:,} inputs) | "
              f"{fmt(rl['ids']['rate'])} | {rl['ids']['rate'] / base:.2f}x |")
    print(f"\nbytes sent to the driver per env step: vlndist fragments {vl_bytes:,.0f} (episode records: ids, "
          f"actions, log-probs, rewards)" + (f"; RLlib episodes {rl[1]['bytes']:,.0f} with features='objects' "
                                             f"(observations as arrays), {rl['ids']['bytes']:,.0f} without"
                                             if 1 in rl else ""))


if __name__ == "__main__":
    sys.exit(main())
