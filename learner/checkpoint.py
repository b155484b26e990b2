"""Checkpoints of a training run: ``RUN/checkpoints/step-<n>/`` holds the weights, the optimiser and algorithm
states, the best policy so far, the replay's snapshot and the counters; written atomically, the newest two
kept; a corrupt one is reported and the one before it used."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from vlndist.replay import RecurrentReplay

if TYPE_CHECKING:
    from .learner import Learner

CHECKPOINT_FORMAT = "vlndist-checkpoint-1"


def save_checkpoint(run: Path, step: int, learner: Learner, state: dict, keep: int = 2) -> Path:
    """``RUN/checkpoints/step-<n>/``: weights (safetensors), optimiser state, best policy, counters. Written
    into a temporary directory, then renamed: a checkpoint directory is complete or absent."""
    from safetensors.torch import save_file

    root = run / "checkpoints"
    root.mkdir(parents=True, exist_ok=True)
    tmp = root / f".step-{step}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    save_file({k: v.contiguous() for k, v in learner.weights().items()}, str(tmp / "weights.safetensors"))
    if state.get("best") is not None:
        save_file({k: v.contiguous() for k, v in state["best"].items()}, str(tmp / "best.safetensors"))
    torch.save(learner.state(), tmp / "optimizer.pt")
    if state.get("replay") is not None:  # the replay snapshot taken at the same update
        state["replay"].save_snapshot(tmp / "replay.msgpack")
    meta = {"format": CHECKPOINT_FORMAT, "step": step, "version": learner.version, "updates": learner.updates,
            "best_sr": state["best_sr"], "mlflow_run_id": state["run_id"], "episodes": state["episodes"]}
    (tmp / "state.json").write_text(json.dumps(meta))
    final = root / f"step-{step}"
    os.replace(tmp, final)
    for old in sorted(root.glob("step-*"), key=lambda p: int(p.name.split("-")[1]))[:-keep]:
        shutil.rmtree(old)
    return final


def load_checkpoint(run: Path) -> tuple[Path, dict]:
    """The newest readable checkpoint of a run (a corrupt one is reported and the previous one used);
    FileNotFoundError when there is none."""
    from safetensors.torch import load_file

    root = run / "checkpoints"
    dirs = sorted(root.glob("step-*"), key=lambda p: int(p.name.split("-")[1]), reverse=True) if root.is_dir() else []
    problems = []
    for d in dirs:
        try:
            meta = json.loads((d / "state.json").read_text())
            if meta.get("format") != CHECKPOINT_FORMAT:
                raise ValueError(f"not a {CHECKPOINT_FORMAT} checkpoint")
            meta["weights"] = load_file(str(d / "weights.safetensors"))
            meta["best"] = load_file(str(d / "best.safetensors")) if (d / "best.safetensors").exists() else None
            meta["optimizer"] = torch.load(d / "optimizer.pt", weights_only=True)
            meta["replay"] = None
            if (d / "replay.msgpack").exists():
                meta["replay"] = RecurrentReplay(1)
                meta["replay"].load_snapshot(d / "replay.msgpack")
            for p in problems:
                print(f"vlndist: warning: skipped corrupt checkpoint {p}", flush=True)
            return d, meta
        except Exception as e:  # any unreadable file in it: report, fall back to the previous checkpoint
            problems.append(f"{d}: {type(e).__name__}: {e}")
    raise FileNotFoundError(f"no readable checkpoint in {root}" + (f" ({'; '.join(problems)})" if problems else ""))
