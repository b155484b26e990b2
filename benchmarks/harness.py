"""What the benchmarks share: argument parsing with ``--quick``, timing, markdown tables, and the common objects
(a training config, its data directory, a :class:`learner.setup.RunSetup`, a small trained run) built through
the public APIs.

Run a benchmark from the repository root as ``python -m benchmarks.NAME`` (or ``python benchmarks/NAME.py``).
``--quick`` runs its whole code path at tiny sizes in seconds: what ``tests/test_benchmarks.py`` runs, so a
benchmark that no longer matches the code fails a test instead of rotting. Quick numbers mean nothing.

Heavy modules (torch, ray, the learner) are imported inside the functions that need them: some benchmarks
set thread environment variables before numpy or torch is first imported.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"

# The tiny synthetic world of every --quick run (the world of ``ablations.py --quick``): 5 houses, generated
# in about a second and cached under VLNDIST_CACHE like any other world.
QUICK_WORLD = {"train_houses": 3, "val_unseen_houses": 1, "test_houses": 1, "train_paths_per_house": 10,
               "val_seen_paths_per_house": 3, "unseen_paths_per_house": 8}
# configs/smoke.yaml cut further for --quick: its tiny model, a few updates, no time budget, one evaluation
QUICK_TRAIN = ["time_budget_s=0", "envs=4", "batch_episodes=4", "eval_every=1000", "checkpoint_every=100000",
               "eval_limit=8", "phases=[{algo: bc, updates: 2}, {algo: reinforce, updates: 1}]"]


# --- arguments --------------------------------------------------------------------------------------------
def parser(doc: str | None, **kwargs) -> argparse.ArgumentParser:
    """An ArgumentParser described by the first line of ``doc`` (the module docstring), with ``--quick``."""
    first = (doc or "").strip().splitlines()
    p = argparse.ArgumentParser(description=first[0] if first else None, **kwargs)
    p.add_argument("--quick", action="store_true",
                   help="tiny sizes: the whole code path in seconds (for tests; the numbers mean nothing)")
    return p


def parse(p: argparse.ArgumentParser, argv=None, quick: dict | None = None) -> argparse.Namespace:
    """``p.parse_args(argv)``; with ``--quick``, the options in ``quick`` default to its tiny values (an
    option given on the command line still wins)."""
    args = p.parse_args(argv)
    if args.quick and quick:
        p.set_defaults(**quick)
        args = p.parse_args(argv)
    return args


# --- timing -----------------------------------------------------------------------------------------------
def timed(fn, seconds: float, batches: int = 5) -> float:
    """Seconds per call of ``fn``: the best of ``batches`` timed batches filling ``seconds`` after one
    untimed call (the best, as ``timeit`` advises: slower batches come from other processes)."""
    fn()
    best = float("inf")
    deadline = time.perf_counter() + seconds
    while time.perf_counter() < deadline or best == float("inf"):
        n, t0 = 0, time.perf_counter()
        while n == 0 or time.perf_counter() - t0 < seconds / batches:
            fn()
            n += 1
        best = min(best, (time.perf_counter() - t0) / n)
    return best


class Stopwatch:
    """``with Stopwatch() as sw: ...``; then ``sw.seconds`` (also readable inside the block)."""

    def __enter__(self) -> "Stopwatch":
        self.t0, self.t1 = time.perf_counter(), None
        return self

    def __exit__(self, *exc) -> None:
        self.t1 = time.perf_counter()

    @property
    def seconds(self) -> float:
        return (self.t1 or time.perf_counter()) - self.t0


def matmul_flops(seconds: float, n: int = 1024) -> float:
    """FLOP/s of an fp32 n^3 matmul on this machine now (the yardstick a model step is compared with)."""
    import torch

    a, b = torch.randn(n, n), torch.randn(n, n)
    return 2 * n ** 3 / timed(lambda: a @ b, seconds)


def flop_counter():
    """``torch.utils.flop_counter.FlopCounterMode`` that also counts the CPU attention kernel: torch's counter
    has formulas for the CUDA kernels of ``scaled_dot_product_attention`` only, so a step's attention would
    be left out of its FLOPs on CPU. Counted as torch counts the CUDA ones (QK^T and the weighted sum of V)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

    def cpu_sdpa(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
        return sdpa_flop_count(query_shape, key_shape, value_shape)

    mapping = {torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: cpu_sdpa}
    return FlopCounterMode(display=False, custom_mapping=mapping)


# --- output -----------------------------------------------------------------------------------------------
def table(header: list, rows: list) -> str:
    """A markdown table (cells are formatted by the caller)."""
    lines = ["| " + " | ".join(str(h) for h in header) + " |", "|---" * len(header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def print_table(header: list, rows: list, title: str | None = None) -> None:
    if title:
        print(f"\n## {title}\n")
    print(table(header, rows), flush=True)


def loadavg() -> str:
    """The 1, 5 and 15 minute load averages (other processes on a shared machine show here)."""
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "n/a"


def usable_cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


# --- the common objects -----------------------------------------------------------------------------------
def config(path: str | Path = "smoke.yaml", overrides=(), quick: bool = False):
    """A training config: ``path`` (a file, or a name in configs/) with ``--set`` style ``overrides``. With
    ``quick``, its synthetic world (where it uses one) is the tiny :data:`QUICK_WORLD`; ``overrides`` come after."""
    from learner.config import load_config

    path = Path(path)
    if not path.is_file() and (CONFIGS / path).is_file():
        path = CONFIGS / path
    first = [f"synthetic={QUICK_WORLD}", "synthetic_seed=0"] if quick else []
    return load_config(path, first + list(overrides))


def data_dir(cfg) -> Path:
    """The config's data directory (a synthetic world is generated and cached on first use)."""
    return cfg.data_spec.resolve()


def world(quick: bool = False) -> Path:
    """The default synthetic world (seed 0), or with ``quick`` the tiny one (:data:`QUICK_WORLD`)."""
    from vlndist.data.spec import DataSpec

    return DataSpec("synthetic", 0, dict(QUICK_WORLD) if quick else {}).resolve()


def setup(cfg, out: Path):
    """:func:`learner.setup.prepare_run`: the run directory, data, features, vocabulary, policy, learner and
    the rollout workers' spec of a training config, exactly as a training builds them."""
    from learner.setup import prepare_run

    return prepare_run(cfg, Path(out))


def train_quick(out: Path, overrides=()) -> Path:
    """A few updates of configs/smoke.yaml on the tiny world into ``out`` (a run directory with ``policy/``,
    as ``vlndist train`` writes it), for the benchmarks that measure a trained run."""
    from learner.local import train

    cfg = config("smoke.yaml", QUICK_TRAIN + list(overrides), quick=True)
    train(cfg, Path(out), quiet=True)
    return Path(out)


@contextlib.contextmanager
def ray_session(num_cpus: int = 2, **kwargs):
    """A local Ray with ``num_cpus`` CPUs for the block (no dashboard, no log forwarding), shut down after."""
    import ray

    ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False, configure_logging=False, **kwargs)
    try:
        yield ray
    finally:
        ray.shutdown()
