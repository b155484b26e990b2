"""Checkpoints of a training run: ``RUN/checkpoints/step-<n>/`` holds the weights, the optimiser and algorithm
states, the best policy so far, the replay's snapshot and the counters; written atomically, the newest two
kept; a corrupt one is reported and the one before it used.

Every checkpoint ends with ``manifest.json``, written last: the size and SHA-256 of each of its files,
checked before anything is loaded, so a flipped bit in the weights or the optimiser state is a corrupt
checkpoint, never a wrong value. A checkpoint without a manifest (written by an older vlndist) still loads,
with a warning that its files are unverified. Entries of ``checkpoints/`` that are not ``step-<number>``
directories are ignored with a warning.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from vlndist.data.errors import WriteError
from vlndist.data.paths import atomic_write_bytes, fsync_dir
from vlndist.replay import RecurrentReplay

if TYPE_CHECKING:
    from .learner import Learner

CHECKPOINT_FORMAT = "vlndist-checkpoint-1"
MANIFEST = "manifest.json"
MANIFEST_FORMAT = "vlndist-checkpoint-manifest-1"
_NAME = re.compile(r"step-(\d+)")


def _warn(message: str) -> None:
    print(f"vlndist: warning: {message}", file=sys.stderr, flush=True)


def checkpoint_dirs(root: Path, warn: bool = False) -> list[tuple[int, Path]]:
    """``(step, path)`` of each ``step-<n>`` directory in ``root``, oldest first; anything else named
    ``step-*`` is skipped (with a warning when ``warn``)."""
    if not root.is_dir():
        return []
    found = []
    for p in sorted(root.glob("step-*")):
        m = _NAME.fullmatch(p.name)
        if m and p.is_dir():
            found.append((int(m.group(1)), p))
        elif warn:
            _warn(f"ignored {p}: not a checkpoint (expected a directory step-<number>)")
    return sorted(found)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
        os.fsync(f.fileno())  # the data is on disk before the manifest says it is complete
    return h.hexdigest()


def write_manifest(directory: Path) -> None:
    """``directory/manifest.json``: the size and SHA-256 of every file in ``directory``, written last and
    atomically."""
    files = {p.name: {"bytes": p.stat().st_size, "sha256": _sha256(p)}
             for p in sorted(directory.iterdir()) if p.is_file() and p.name != MANIFEST}
    atomic_write_bytes(directory / MANIFEST, json.dumps({"format": MANIFEST_FORMAT, "files": files}, indent=1).encode())


def verify_manifest(directory: Path) -> bool:
    """Check ``directory``'s files against its manifest: True when they match, False when there is no
    manifest (an unverified checkpoint); a ValueError naming the file that is missing, unlisted or changed."""
    path = directory / MANIFEST
    if not path.exists():
        return False
    try:
        manifest = json.loads(path.read_bytes())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: unreadable manifest ({e})") from None
    files = manifest.get("files") if isinstance(manifest, dict) and manifest.get("format") == MANIFEST_FORMAT else None
    if not isinstance(files, dict) or not all(
            isinstance(v, dict) and isinstance(v.get("bytes"), int) and isinstance(v.get("sha256"), str)
            for v in files.values()):
        raise ValueError(f"{path}: not a {MANIFEST_FORMAT} manifest")
    for name, entry in files.items():
        f = directory / name
        if Path(name).name != name or not f.is_file():
            raise ValueError(f"{f}: listed in {MANIFEST} but missing")
        if f.stat().st_size != entry["bytes"]:
            raise ValueError(f"{f}: {f.stat().st_size} bytes, the manifest says {entry['bytes']} (the file is corrupt)")
        if _sha256(f) != entry["sha256"]:
            raise ValueError(f"{f}: SHA-256 differs from the manifest's (the file is corrupt)")
    extra = sorted(p.name for p in directory.iterdir() if p.name != MANIFEST and p.name not in files)
    if extra:
        raise ValueError(f"{directory / extra[0]}: not listed in {MANIFEST}")
    return True


def save_checkpoint(run: Path, step: int, learner: Learner, state: dict, keep: int = 2) -> Path:
    """``RUN/checkpoints/step-<n>/``: weights (safetensors), optimiser state, best policy, counters and the
    manifest of their checksums. Written into a temporary directory, then renamed: a checkpoint directory is
    complete or absent. A failed write (a full disk) removes the temporary directory and raises a
    :class:`~vlndist.data.errors.WriteError` naming the checkpoint."""
    from safetensors.torch import save_file

    root = run / "checkpoints"
    tmp = root / f".step-{step}.tmp"
    final = root / f"step-{step}"
    replaced = root / f".step-{step}.replaced"
    try:
        root.mkdir(parents=True, exist_ok=True)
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
        write_manifest(tmp)
        fsync_dir(tmp)
        if final.exists():  # a checkpoint of this step already (a corrupt one a resumed run skipped): replaced
            if replaced.exists():
                shutil.rmtree(replaced)
            os.replace(final, replaced)
        os.replace(tmp, final)
        fsync_dir(root)
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        if replaced.exists() and not final.exists():
            os.replace(replaced, final)
        done = [p for s, p in checkpoint_dirs(root) if s != step]
        left = f"the newest complete one is {done[-1]}" if done else "there is no complete one"
        raise WriteError(final, e, f"cannot write checkpoint {final}: {e.strerror or e} (the disk may be full, or "
                                   f"{root} not writable); nothing of this checkpoint was kept, {left}") from e
    shutil.rmtree(replaced, ignore_errors=True)
    for _, old in checkpoint_dirs(root)[:-keep]:
        shutil.rmtree(old)
    return final


def _read(path: Path, load):
    """``load(path)``, any error raised as a ValueError naming the file."""
    try:
        return load(path)
    except Exception as e:  # safetensors, torch and json raise their own types for damaged files
        raise ValueError(f"{path}: {type(e).__name__}: {e}") from None


def load_checkpoint(run: Path) -> tuple[Path, dict]:
    """The newest readable checkpoint of a run: its files checked against its manifest, then loaded. A
    corrupt one is reported (a warning naming the file) and the previous one used; FileNotFoundError when
    there is none."""
    from safetensors.torch import load_file

    root = run / "checkpoints"
    problems = []
    for _, d in reversed(checkpoint_dirs(root, warn=True)):
        try:
            verified = verify_manifest(d)
            meta = _read(d / "state.json", lambda p: json.loads(p.read_text()))
            if not isinstance(meta, dict) or meta.get("format") != CHECKPOINT_FORMAT:
                raise ValueError(f"{d / 'state.json'}: not a {CHECKPOINT_FORMAT} checkpoint")
            meta["weights"] = _read(d / "weights.safetensors", lambda p: load_file(str(p)))
            best = d / "best.safetensors"
            meta["best"] = _read(best, lambda p: load_file(str(p))) if best.exists() else None
            meta["optimizer"] = _read(d / "optimizer.pt", lambda p: torch.load(p, weights_only=True))
            meta["replay"] = None
            if (d / "replay.msgpack").exists():
                meta["replay"] = RecurrentReplay(1)
                meta["replay"].load_snapshot(d / "replay.msgpack")  # a ValueError naming the file
            meta["verified"] = verified
        except Exception as e:  # any unreadable file in it: report, fall back to the previous checkpoint
            problems.append(f"{d}: {e}")
            continue
        for p in problems:
            _warn(f"skipped corrupt checkpoint {p}")
        if not verified:
            _warn(f"checkpoint {d} has no {MANIFEST} (written by an older vlndist): its files are unverified")
        return d, meta
    raise FileNotFoundError(f"no readable checkpoint in {root}" + (f" ({'; '.join(problems)})" if problems else ""))
