"""The Tree-Transformer's acting step at this checkout against another git revision, side by side.

    python -m benchmarks.step_ab --base REV [--threads 2] [--rounds 12]
    python -m benchmarks.step_ab --quick      (against HEAD, B = 8, two short rounds on the tiny world)

Both versions of ``vlndist/models/tree_transformer.py`` (this checkout's and ``git show REV:...``, loaded as a
separate module) get the same weights and the same B = 64 inputs (the default synthetic world, a few steps
in), for the tree model in the tree space and the sequential baseline in the panoramic space. It checks the
logits agree, then alternates short timed batches of the two (``act(..., only_logits=True)``, language
cached) and prints decisions/s of each (best batch), the median of the paired ratios (the machine is
shared: alternation keeps the comparison fair), and this checkout's FLOPs per decision and fraction of an
fp32 1024^3 matmul's rate measured in the same run.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import tempfile
import time
from pathlib import Path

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
else:  # python benchmarks/step_ab.py: this folder, not the repository root, is on sys.path
    import harness

MODULE = "vlndist/models/tree_transformer.py"


def base_module(rev: str, tmp: Path):
    """The module file at ``rev``, its relative imports made absolute, imported under another name."""
    text = subprocess.run(["git", "show", f"{rev}:{MODULE}"], cwd=harness.ROOT, check=True, capture_output=True,
                          text=True).stdout
    text = text.replace("from .", "from vlndist.models.")
    path = tmp / "base_tree_transformer.py"
    path.write_text(text)
    spec = importlib.util.spec_from_file_location("base_tree_transformer", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up while the class is built
    spec.loader.exec_module(mod)
    return mod


def main(argv: list[str] | None = None) -> int:
    ap = harness.parser(__doc__)
    ap.add_argument("--base", help="git revision to compare against (e.g. HEAD~3; --quick: HEAD)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=12)
    args = harness.parse(ap, argv, quick={"base": "HEAD", "rounds": 2})
    if not args.base:
        ap.error("--base REV is required")
    torch.set_num_threads(args.threads)
    B, batch_s, matmul_s = (8, 0.05, 0.1) if args.quick else (64, 0.25, 1.0)
    with tempfile.TemporaryDirectory() as tmp:
        base = base_module(args.base, Path(tmp))
        data = DataDir(harness.world(quick=args.quick))
        vocab = Vocabulary.build(e.instruction for e in data.episodes("train"))
        features = FeatureStore.open(data.root, "objects")
        print(f"torch {torch.__version__}, {args.threads} threads, B = {B}, base {args.base}")
        rows = []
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
                with harness.flop_counter() as fc:
                    new.act(langs["this"], None, x, only_logits=True)
                times: dict[str, list[float]] = {"base": [], "this": []}
                for _ in range(args.rounds):
                    for k, m in models.items():
                        for _ in range(3):
                            m.act(langs[k], None, x, only_logits=True)
                        n, t0 = 0, time.perf_counter()
                        while time.perf_counter() - t0 < batch_s:
                            m.act(langs[k], None, x, only_logits=True)
                            n += 1
                        times[k].append((time.perf_counter() - t0) / n)
            peak = harness.matmul_flops(matmul_s)
            ratio = float(np.median([o / t for o, t in zip(times["base"], times["this"])]))
            flops = fc.get_total_flops()
            best = min(times["this"])
            rows.append([label, space, f"{B / min(times['base']):,.0f}", f"{B / best:,.0f}", f"{ratio:.2f}x",
                         f"{diff:.1e}", f"{flops / B / 1e6:.1f}",
                         f"{flops / best / peak:.1%} (matmul {peak / 1e9:.0f} GFLOP/s)"])
    harness.print_table(["model", "space", "base decisions/s", "this decisions/s", "paired ratio (median)",
                         "max logit diff", "MFLOP/decision", "of matmul FLOP/s (this)"], rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
