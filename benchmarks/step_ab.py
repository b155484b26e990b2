"""The Tree-Transformer's acting step at this checkout against another git revision, side by side.

    python benchmarks/step_ab.py --base REV [--threads 2] [--rounds 12]

Both versions of ``vlndist/models/tree_transformer.py`` (this checkout's and ``git show REV:...``, loaded as a
separate module) get the same weights and the same B = 64 inputs (the default synthetic world, a few steps
in), for the tree model in the tree space and the sequential baseline in the panoramic space. It checks the
logits agree, then alternates short timed batches of the two (``act(..., only_logits=True)``, language
cached) and prints decisions/s of each (best batch), the median of the paired ratios (the machine is
shared: alternation keeps the comparison fair), and this checkout's FLOPs per decision and fraction of an
fp32 1024^3 matmul's rate measured in the same run.
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from policy_speed import FLOP_FORMULAS, matmul_flops  # noqa: E402
from vlndist.data import DataDir  # noqa: E402
from vlndist.data.features import FeatureStore  # noqa: E402
from vlndist.data.synth import generate_world  # noqa: E402
from vlndist.data.tokenizer import Vocabulary  # noqa: E402
from vlndist.env.batch import BatchEnv  # noqa: E402
from vlndist.env.config import EnvConfig  # noqa: E402
from vlndist.models import InputBuilder, build_policy  # noqa: E402

MODULE = "vlndist/models/tree_transformer.py"


def base_module(rev: str, tmp: Path):
    """The module file at ``rev``, its relative imports made absolute, imported under another name."""
    text = subprocess.run(["git", "show", f"{rev}:{MODULE}"], cwd=ROOT, check=True, capture_output=True,
                          text=True).stdout
    text = text.replace("from .", "from vlndist.models.")
    path = tmp / "base_tree_transformer.py"
    path.write_text(text)
    spec = importlib.util.spec_from_file_location("base_tree_transformer", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up while the class is built
    spec.loader.exec_module(mod)
    return mod


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True, help="git revision to compare against (e.g. HEAD~3)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=12)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    B = 64
    with tempfile.TemporaryDirectory() as tmp:
        base = base_module(args.base, Path(tmp))
        generate_world(Path(tmp) / "w", seed=0)
        data = DataDir(Path(tmp) / "w")
        vocab = Vocabulary.build(e.instruction for e in data.episodes("train"))
        features = FeatureStore.open(data.root, "objects")
        print(f"torch {torch.__version__}, {args.threads} threads, B = {B}, base {args.base}")
        print("| model | space | base decisions/s | this decisions/s | paired ratio (median) | max logit diff | "
              "MFLOP/decision | of matmul FLOP/s (this) |")
        print("|---|---|---|---|---|---|---|---|")
        for label, cfg, space in [("Tree-Transformer", {}, "tree"),
                                  ("sequential baseline", {"history": "sequence"}, "panoramic")]:
            env = BatchEnv(data, "val_unseen", B, EnvConfig(action_space=space), vocab=vocab)
            obs = env.reset(seed=0)
            rng = np.random.default_rng(0)
            for _ in range(3):
                obs, *_ = env.step((rng.random(B) * obs["num_candidates"]).astype(np.int64))
            x = InputBuilder(env.world, features)(obs)
            tokens = torch.from_numpy(obs["instruction"]).long()
            new = build_policy("tree_transformer", cfg, len(vocab), features.dim).eval()
            old = base.TreeTransformer(new.config, len(vocab), features.dim).eval()
            old.load_state_dict(new.state_dict())
            models = {"base": old, "this": new}
            with torch.inference_mode():
                langs = {k: m.encode_language(tokens, (tokens != 0).sum(1)) for k, m in models.items()}
                lo = old.act(langs["base"], None, x, only_logits=True).logits
                ln = new.act(langs["this"], None, x, only_logits=True).logits
                fin = torch.isfinite(lo)
                if not torch.equal(fin, torch.isfinite(ln)):
                    raise SystemExit(f"{label}: the two versions mask different candidates")
                diff = float((lo[fin] - ln[fin]).abs().max())
                with FlopCounterMode(display=False, custom_mapping=FLOP_FORMULAS) as fc:
                    new.act(langs["this"], None, x, only_logits=True)
                times: dict[str, list[float]] = {"base": [], "this": []}
                for _ in range(args.rounds):
                    for k, m in models.items():
                        for _ in range(3):
                            m.act(langs[k], None, x, only_logits=True)
                        n, t0 = 0, time.perf_counter()
                        while time.perf_counter() - t0 < 0.25:
                            m.act(langs[k], None, x, only_logits=True)
                            n += 1
                        times[k].append((time.perf_counter() - t0) / n)
            peak = matmul_flops(1.0)
            ratio = float(np.median([o / t for o, t in zip(times["base"], times["this"])]))
            flops = fc.get_total_flops()
            best = min(times["this"])
            print(f"| {label} | {space} | {B / min(times['base']):,.0f} | {B / best:,.0f} | {ratio:.2f}x | {diff:.1e} | "
                  f"{flops / B / 1e6:.1f} | {flops / best / peak:.1%} (matmul {peak / 1e9:.0f} GFLOP/s) |")


if __name__ == "__main__":
    main()
