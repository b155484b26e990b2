"""Decisions per second of each policy at its default size, beside the env's steps per second.

    python -m benchmarks.policy_speed [--threads 2] [--seconds 2]
    python -m benchmarks.policy_speed --step-variants [--threads 2] [--seconds 2]
    python -m benchmarks.policy_speed --widths 64,128,192,256 [--rounds 2] [--threads 2] [--seconds 2]
    python -m benchmarks.policy_speed --quick

For every model: parameter count; decisions/s of one acting step (language cached, inputs built beforehand,
``act(..., only_logits=True)`` as rollout workers, evaluation and the endpoint call it; beside it the same
step with the value, twin Q and auxiliary heads the learner needs) at B = 1 and 64; the env's steps/s at
the same B and action space (so the env's share of a rollout step shows); the model's FLOPs per decision
(counted by torch.utils.flop_counter on one step, the CPU attention kernel included) times decisions/s, as a
fraction of a plain fp32 matmul's FLOP/s measured in the same run. Observations come from the default
synthetic world (generated once, cached under ``VLNDIST_CACHE``) with the ``objects`` features.

``--step-variants`` times the default Tree-Transformer's acting step at B = 64 three ways, alternated over
three rounds in one run so machine load hits them alike: eager fp32 (what the workers run), the same step
under ``torch.compile(dynamic=True)``, and under ``torch.autocast("cpu", torch.bfloat16)``; with the fp32
and bf16 1024^3 matmuls timed in every round, the compile time and each variant's largest logit difference.

``--widths`` times the Tree-Transformer's acting step at B = 64 at each ``hidden`` size (``ffn`` twice that,
every other option its default; 128 is the default size, 64 what the training configs use), the widths
alternated over ``--rounds`` rounds with the fp32 matmul timed in each: how the fraction of the matmul's
FLOP/s grows with the width of the step's matmuls.

``--quick``: on the tiny synthetic world, B = 8 for 64, short timings; without ``--step-variants`` or
``--widths`` it prints all three tables (widths 16 and 32; the step variants without ``torch.compile``, whose
compilation alone takes minutes on two cores).
"""

from __future__ import annotations

import sys
import time

import numpy as np
import torch

from vlndist.data import DataDir
from vlndist.data.features import FeatureStore
from vlndist.data.tokenizer import Vocabulary
from vlndist.env.batch import BatchEnv
from vlndist.env.config import EnvConfig
from vlndist.models import InputBuilder, build_policy

if __package__:
    from . import harness
else:  # python benchmarks/policy_speed.py: this folder, not the repository root, is on sys.path
    import harness

VARIANTS = [  # (label, model, config, action space)
    ("Tree-Transformer", "tree_transformer", {}, "tree"),
    ("sequential baseline", "tree_transformer", {"history": "sequence"}, "panoramic"),
    ("AVAST (VRNN)", "avast", {"tracker": "avast"}, "panoramic"),
    ("AST (LSTM)", "avast", {"tracker": "ast"}, "panoramic"),
]


def random_steps(data, vocab, features, B: int, space: str, n: int):
    """An env of B val_unseen episodes after ``n`` random steps (so trees have branches), with the model
    inputs of each of those steps: ``(env, obs, build, inputs, rng)``."""
    env = BatchEnv(data, "val_unseen", B, EnvConfig(action_space=space), vocab=vocab)
    obs = env.reset(seed=0)
    rng = np.random.default_rng(0)
    build = InputBuilder(env.world, features)
    inputs = []
    for _ in range(n):
        obs, *_ = env.step((rng.random(B) * obs["num_candidates"]).astype(np.int64))
        inputs.append(build(obs))
    return env, obs, build, inputs, rng


def step_variants(data, vocab, features, seconds: float, rounds: int = 3, B: int = 64,
                  with_compile: bool = True) -> None:
    """The ``--step-variants`` table (module docstring); ``with_compile=False`` leaves torch.compile out."""
    policy = build_policy("tree_transformer", {}, len(vocab), features.dim).eval()
    _, obs, _, steps, _ = random_steps(data, vocab, features, B, "tree", 6)  # compiled code meets 6 shapes
    x = steps[2]
    tokens = torch.from_numpy(obs["instruction"]).long()
    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    a16, b16 = a.bfloat16(), b.bfloat16()
    with torch.inference_mode():
        lang = policy.encode_language(tokens, (tokens != 0).sum(1))
        eager = lambda x=x: policy.act(lang, None, x, only_logits=True)  # noqa: E731
        ref = eager().logits
        with harness.flop_counter() as fc:
            eager()
        flops = fc.get_total_flops()

        def bf16():
            with torch.autocast("cpu", dtype=torch.bfloat16):
                return policy.act(lang, None, x, only_logits=True)

        variants = {"eager fp32": eager}
        if with_compile:
            t0 = time.perf_counter()
            compiled_act = torch.compile(policy.act, dynamic=True)
            for step in steps:
                compiled_act(lang, None, step, only_logits=True)
            print(f"torch.compile(dynamic=True): {time.perf_counter() - t0:.0f} s to compile for {len(steps)} step "
                  "shapes\n")
            variants["torch.compile"] = lambda: compiled_act(lang, None, x, only_logits=True)
        else:
            print("torch.compile: left out (--quick: its compilation alone takes minutes)\n")
        variants["bf16 autocast"] = bf16
        finite = torch.isfinite(ref)
        diff = {k: float((f().logits.float() - ref).abs()[finite].max()) for k, f in variants.items()}
        rows = []
        for r in range(rounds):
            p32 = 2 * 1024 ** 3 / harness.timed(lambda: a @ b, seconds / 2)
            p16 = 2 * 1024 ** 3 / harness.timed(lambda: a16 @ b16, seconds / 2)
            t = {k: harness.timed(f, seconds) for k, f in variants.items()}
            rows += [[r, f"{p32 / 1e9:.0f} / {p16 / 1e9:.0f}", k, f"{B / t[k]:,.0f}", f"{flops / t[k] / p32:.1%}",
                      f"{flops / t[k] / p16:.1%}", f"{t['eager fp32'] / t[k]:.2f}x", f"{diff[k]:.1e}"]
                     for k in variants]
    harness.print_table(["round", "fp32 / bf16 matmul GFLOP/s", "variant", "decisions/s", "of fp32 matmul FLOP/s",
                         "of bf16 matmul", "vs eager", "max logit diff"], rows)


def width_sweep(data, vocab, features, widths: list[int], seconds: float, rounds: int, B: int = 64) -> None:
    """The ``--widths`` table (module docstring)."""
    _, obs, _, steps, _ = random_steps(data, vocab, features, B, "tree", 3)
    x = steps[-1]
    tokens = torch.from_numpy(obs["instruction"]).long()
    rows = []
    for r in range(rounds):
        peak = harness.matmul_flops(seconds / 2)
        for h in widths:
            cfg = {} if h == 128 else {"hidden": h, "ffn": 2 * h}  # 128 / 256 is the default
            policy = build_policy("tree_transformer", cfg, len(vocab), features.dim).eval()
            with torch.inference_mode():
                lang = policy.encode_language(tokens, (tokens != 0).sum(1))
                state = policy.initial_state(lang)
                per_call = harness.timed(lambda: policy.act(lang, state, x, only_logits=True), seconds)
                with harness.flop_counter() as fc:
                    policy.act(lang, state, x, only_logits=True)
            flops = fc.get_total_flops()
            params = sum(p.numel() for p in policy.parameters())
            rows.append([r, f"{peak / 1e9:.0f}", h, f"{params:,}", f"{B / per_call:,.0f}", f"{flops / B / 1e6:.1f}",
                         f"{flops / per_call / peak:.1%}"])
    harness.print_table(["round", "fp32 matmul GFLOP/s", "hidden", "parameters", "decisions/s", "MFLOP/decision",
                         "of matmul FLOP/s"], rows)


def main(argv: list[str] | None = None) -> int:
    ap = harness.parser(__doc__)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--step-variants", action="store_true",
                    help="time the Tree-Transformer step eager, compiled and under bf16 autocast, side by side")
    ap.add_argument("--widths", default="", help="comma-separated hidden sizes: the Tree-Transformer step at B = 64 "
                    "at each width instead of the table of models")
    ap.add_argument("--rounds", type=int, default=2, help="rounds of --widths, alternated")
    args = harness.parse(ap, argv, quick={"seconds": 0.05, "rounds": 1})
    try:
        widths = [int(w) for w in args.widths.split(",") if w.strip()]
    except ValueError:
        ap.error(f"--widths must be comma-separated integers, got {args.widths!r}")
    if any(w < 4 or w % 4 for w in widths):
        ap.error(f"--widths must be multiples of 4 (the default 4 heads), got {args.widths!r}")
    torch.set_num_threads(args.threads)
    big = 8 if args.quick else 64  # the batched acting step's B
    data = DataDir(harness.world(quick=args.quick))
    vocab = Vocabulary.build(e.instruction for e in data.episodes("train"))
    features = FeatureStore.open(data.root, "objects")
    if args.step_variants:
        step_variants(data, vocab, features, args.seconds, rounds=1 if args.quick else 3, B=big,
                      with_compile=not args.quick)
        return 0
    if widths:
        width_sweep(data, vocab, features, widths, args.seconds, args.rounds, B=big)
        return 0
    peak = harness.matmul_flops(args.seconds)
    print(f"torch {torch.__version__}, {args.threads} threads; fp32 1024^3 matmul: {peak / 1e9:.1f} GFLOP/s\n")
    rows = []
    for label, name, cfg, space in VARIANTS:
        policy = build_policy(name, cfg, len(vocab), features.dim).eval()
        params = sum(p.numel() for p in policy.parameters())
        for B in (1, big):
            env, obs, build, inputs, rng = random_steps(data, vocab, features, B, space, 3)
            x = inputs[-1]
            tokens = torch.from_numpy(obs["instruction"]).long()
            with torch.inference_mode():
                lang = policy.encode_language(tokens, (tokens != 0).sum(1))
                state = policy.initial_state(lang)
                # acting (rollouts, evaluation, serving) asks for the logits and the new state only
                per_call = harness.timed(lambda: policy.act(lang, state, x, only_logits=True), args.seconds)
                full_call = harness.timed(lambda: policy.act(lang, state, x), args.seconds / 2)
                with harness.flop_counter() as fc:
                    policy.act(lang, state, x, only_logits=True)
            build_s = harness.timed(lambda: build(obs), args.seconds / 2)
            u = rng.random((4096, B))
            k = [0]

            def env_step():
                env.step((u[k[0] % 4096] * env.obs["num_candidates"]).astype(np.int64))
                k[0] += 1

            env_s = harness.timed(env_step, args.seconds / 2)
            flops = fc.get_total_flops() / B
            dps = B / per_call
            rows.append([label, space, B, f"{params:,}", f"{dps:,.0f}", f"{B / full_call:,.0f}", f"{B / build_s:,.0f}",
                         f"{B / env_s:,.0f}", f"{flops / 1e6:.1f}", f"{flops * dps / peak:.1%}"])
    harness.print_table(["model", "space", "B", "parameters", "decisions/s", "with all heads", "input build/s",
                         "env steps/s", "MFLOP/decision", "of matmul FLOP/s"], rows)
    if args.quick:  # the other two tables' code paths, at tiny sizes
        print()
        width_sweep(data, vocab, features, [16, 32], args.seconds, args.rounds, B=big)
        print()
        step_variants(data, vocab, features, args.seconds, rounds=1, B=big, with_compile=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
