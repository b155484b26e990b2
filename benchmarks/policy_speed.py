"""Decisions per second of each policy at its default size, beside the env's steps per second.

    python benchmarks/policy_speed.py [--threads 2] [--seconds 2]
    python benchmarks/policy_speed.py --step-variants [--threads 2] [--seconds 2]
    python benchmarks/policy_speed.py --widths 64,128,192,256 [--rounds 2] [--threads 2] [--seconds 2]

For every model: parameter count; decisions/s of one acting step (language cached, inputs built beforehand,
``act(..., only_logits=True)`` as rollout workers, evaluation and the endpoint call it; beside it the same
step with the value, twin Q and auxiliary heads the learner needs) at B = 1 and 64; the env's steps/s at
the same B and action space (so the env's share of a rollout step shows); the model's FLOPs per decision
(counted by torch.utils.flop_counter on one step, the CPU attention kernel included) times decisions/s, as a
fraction of a plain fp32 matmul's FLOP/s measured in the same run. Observations come from the default
synthetic world (generated into a temporary directory) with the ``objects`` features.

``--step-variants`` times the default Tree-Transformer's acting step at B = 64 three ways, alternated over
three rounds in one run so machine load hits them alike: eager fp32 (what the workers run), the same step
under ``torch.compile(dynamic=True)``, and under ``torch.autocast("cpu", torch.bfloat16)``; with the fp32
and bf16 1024^3 matmuls timed in every round, the compile time and each variant's largest logit difference.

``--widths`` times the Tree-Transformer's acting step at B = 64 at each ``hidden`` size (``ffn`` twice that,
every other option its default; 128 is the default size, 64 what the training configs use), the widths
alternated over ``--rounds`` rounds with the fp32 matmul timed in each: how the fraction of the matmul's
FLOP/s grows with the width of the step's matmuls.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vlndist.data import DataDir  # noqa: E402
from vlndist.data.features import FeatureStore  # noqa: E402
from vlndist.data.synth import generate_world  # noqa: E402
from vlndist.data.tokenizer import Vocabulary  # noqa: E402
from vlndist.env.batch import BatchEnv  # noqa: E402
from vlndist.env.config import EnvConfig  # noqa: E402
from vlndist.models import InputBuilder, build_policy  # noqa: E402

VARIANTS = [  # (label, model, config, action space)
    ("Tree-Transformer", "tree_transformer", {}, "tree"),
    ("sequential baseline", "tree_transformer", {"history": "sequence"}, "panoramic"),
    ("AVAST (VRNN)", "avast", {"tracker": "avast"}, "panoramic"),
    ("AST (LSTM)", "avast", {"tracker": "ast"}, "panoramic"),
]


def timed(fn, seconds: float) -> float:
    """Seconds per call: the best of several timed batches (the machine is shared)."""
    fn()
    best = float("inf")
    deadline = time.perf_counter() + seconds
    while time.perf_counter() < deadline:
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds / 5:
            fn()
            n += 1
        best = min(best, (time.perf_counter() - t0) / n)
    return best


def _cpu_sdpa_flops(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
    """The CPU kernel of ``scaled_dot_product_attention`` has no formula in torch's FLOP counter (the CUDA
    ones do): count it the same way, QK^T and the weighted sum of V."""
    return sdpa_flop_count(query_shape, key_shape, value_shape)


# counted like torch's own formula for the CUDA kernels, so a step's attention is not left out of its FLOPs
FLOP_FORMULAS = {torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: _cpu_sdpa_flops}


def matmul_flops(seconds: float, n: int = 1024) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    return 2 * n ** 3 / timed(lambda: a @ b, seconds)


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


def step_variants(data, vocab, features, seconds: float, rounds: int = 3) -> None:
    """The ``--step-variants`` table (module docstring)."""
    policy = build_policy("tree_transformer", {}, len(vocab), features.dim).eval()
    B = 64
    _, obs, _, steps, _ = random_steps(data, vocab, features, B, "tree", 6)  # compiled code meets 6 shapes
    x = steps[2]
    tokens = torch.from_numpy(obs["instruction"]).long()
    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    a16, b16 = a.bfloat16(), b.bfloat16()
    with torch.inference_mode():
        lang = policy.encode_language(tokens, (tokens != 0).sum(1))
        eager = lambda x=x: policy.act(lang, None, x, only_logits=True)  # noqa: E731
        ref = eager().logits
        with FlopCounterMode(display=False, custom_mapping=FLOP_FORMULAS) as fc:
            eager()
        flops = fc.get_total_flops()
        t0 = time.perf_counter()
        compiled_act = torch.compile(policy.act, dynamic=True)
        for s in steps:
            compiled_act(lang, None, s, only_logits=True)
        compile_s = time.perf_counter() - t0

        def bf16():
            with torch.autocast("cpu", dtype=torch.bfloat16):
                return policy.act(lang, None, x, only_logits=True)

        variants = {"eager fp32": eager, "torch.compile": lambda: compiled_act(lang, None, x, only_logits=True),
                    "bf16 autocast": bf16}
        finite = torch.isfinite(ref)
        diff = {k: float((f().logits.float() - ref).abs()[finite].max()) for k, f in variants.items()}
        print(f"torch.compile(dynamic=True): {compile_s:.0f} s to compile for {len(steps)} step shapes\n")
        print("| round | fp32 / bf16 matmul GFLOP/s | variant | decisions/s | of fp32 matmul FLOP/s | "
              "of bf16 matmul | vs eager | max logit diff |")
        print("|---|---|---|---|---|---|---|---|")
        for r in range(rounds):
            p32 = 2 * 1024 ** 3 / timed(lambda: a @ b, seconds / 2)
            p16 = 2 * 1024 ** 3 / timed(lambda: a16 @ b16, seconds / 2)
            t = {k: timed(f, seconds) for k, f in variants.items()}
            for k in variants:
                print(f"| {r} | {p32 / 1e9:.0f} / {p16 / 1e9:.0f} | {k} | {B / t[k]:,.0f} | {flops / t[k] / p32:.1%} | "
                      f"{flops / t[k] / p16:.1%} | {t['eager fp32'] / t[k]:.2f}x | {diff[k]:.1e} |")


def width_sweep(data, vocab, features, widths: list[int], seconds: float, rounds: int) -> None:
    """The ``--widths`` table (module docstring)."""
    _, obs, _, steps, _ = random_steps(data, vocab, features, 64, "tree", 3)
    x, B = steps[-1], 64
    tokens = torch.from_numpy(obs["instruction"]).long()
    print("| round | fp32 matmul GFLOP/s | hidden | parameters | decisions/s | MFLOP/decision | of matmul FLOP/s |")
    print("|---|---|---|---|---|---|---|")
    for r in range(rounds):
        peak = matmul_flops(seconds / 2)
        for h in widths:
            cfg = {} if h == 128 else {"hidden": h, "ffn": 2 * h}  # 128 / 256 is the default
            policy = build_policy("tree_transformer", cfg, len(vocab), features.dim).eval()
            with torch.inference_mode():
                lang = policy.encode_language(tokens, (tokens != 0).sum(1))
                state = policy.initial_state(lang)
                per_call = timed(lambda: policy.act(lang, state, x, only_logits=True), seconds)
                with FlopCounterMode(display=False, custom_mapping=FLOP_FORMULAS) as fc:
                    policy.act(lang, state, x, only_logits=True)
            flops = fc.get_total_flops()
            params = sum(p.numel() for p in policy.parameters())
            print(f"| {r} | {peak / 1e9:.0f} | {h} | {params:,} | {B / per_call:,.0f} | {flops / B / 1e6:.1f} | "
                  f"{flops / per_call / peak:.1%} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--step-variants", action="store_true",
                    help="time the Tree-Transformer step eager, compiled and under bf16 autocast, side by side")
    ap.add_argument("--widths", default="", help="comma-separated hidden sizes: the Tree-Transformer step at B = 64 "
                    "at each width instead of the table of models")
    ap.add_argument("--rounds", type=int, default=2, help="rounds of --widths, alternated")
    args = ap.parse_args()
    try:
        widths = [int(w) for w in args.widths.split(",") if w.strip()]
    except ValueError:
        ap.error(f"--widths must be comma-separated integers, got {args.widths!r}")
    if any(w < 4 or w % 4 for w in widths):
        ap.error(f"--widths must be multiples of 4 (the default 4 heads), got {args.widths!r}")
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        generate_world(Path(tmp) / "w", seed=0)
        data = DataDir(Path(tmp) / "w")
        vocab = Vocabulary.build(e.instruction for e in data.episodes("train"))
        features = FeatureStore.open(data.root, "objects")
        if args.step_variants:
            return step_variants(data, vocab, features, args.seconds)
        if widths:
            return width_sweep(data, vocab, features, widths, args.seconds, args.rounds)
        peak = matmul_flops(args.seconds)
        print(f"torch {torch.__version__}, {args.threads} threads; fp32 1024^3 matmul: {peak / 1e9:.1f} GFLOP/s\n")
        rows = []
        for label, name, cfg, space in VARIANTS:
            policy = build_policy(name, cfg, len(vocab), features.dim).eval()
            params = sum(p.numel() for p in policy.parameters())
            for B in (1, 64):
                env, obs, build, inputs, rng = random_steps(data, vocab, features, B, space, 3)
                x = inputs[-1]
                tokens = torch.from_numpy(obs["instruction"]).long()
                with torch.inference_mode():
                    lang = policy.encode_language(tokens, (tokens != 0).sum(1))
                    state = policy.initial_state(lang)
                    # acting (rollouts, evaluation, serving) asks for the logits and the new state only
                    per_call = timed(lambda: policy.act(lang, state, x, only_logits=True), args.seconds)
                    full_call = timed(lambda: policy.act(lang, state, x), args.seconds / 2)
                    with FlopCounterMode(display=False, custom_mapping=FLOP_FORMULAS) as fc:
                        policy.act(lang, state, x, only_logits=True)
                build_s = timed(lambda: build(obs), args.seconds / 2)
                u = rng.random((4096, B))
                k = [0]

                def env_step():
                    env.step((u[k[0] % 4096] * env.obs["num_candidates"]).astype(np.int64))
                    k[0] += 1

                env_s = timed(env_step, args.seconds / 2)
                flops = fc.get_total_flops() / B
                dps = B / per_call
                rows.append((label, space, B, params, dps, B / full_call, B / build_s, B / env_s, flops,
                             flops * dps / peak))
        print("| model | space | B | parameters | decisions/s | with all heads | input build/s | env steps/s | "
              "MFLOP/decision | of matmul FLOP/s |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        for label, space, B, params, dps, full, bps, eps, flops, frac in rows:
            print(f"| {label} | {space} | {B} | {params:,} | {dps:,.0f} | {full:,.0f} | {bps:,.0f} | {eps:,.0f} | "
                  f"{flops / 1e6:.1f} | {frac:.1%} |")


if __name__ == "__main__":
    main()
