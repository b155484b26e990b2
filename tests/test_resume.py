"""--resume: a training killed with SIGKILL between checkpoints and resumed ends exactly as an uninterrupted
one (same weights, counters, replay contents and MLflow run), through BC, DAgger and SAC-discrete phases.

Bit for bit at one torch thread: with two, two *uninterrupted* runs already differ in float rounding now and
then (measured: 2 of 8 repeats under load, up to 4e-3 in a weight after 12 updates), so the comparison would
test the CPU kernels' threading, not the resume."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

ROOT = Path(__file__).resolve().parents[1]
SETTINGS = ["phases=[{algo: bc, updates: 3}, {algo: dagger, updates: 3}, {algo: sac, updates: 6}]",
            "demo_episodes=8", "demo_ratio=0.25", "checkpoint_every=3", "eval_every=6", "time_budget_s=0",
            "torch_threads=1"]


def _train(out: Path, *extra: str, wait: bool = True):
    cmd = [sys.executable, "-m", "vlndist", "train", *extra]
    if "--resume" not in extra:
        cmd += ["--config", str(ROOT / "configs" / "smoke.yaml"), "--out", str(out)]
        for s in SETTINGS:
            cmd += ["--set", s]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=dict(os.environ), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    if wait:
        proc.text = proc.communicate(timeout=600)[0].decode()
        assert proc.returncode == 0, proc.text
    return proc


@pytest.mark.slow
def test_killed_and_resumed_run_ends_like_an_uninterrupted_one(tmp_path):
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    _train(whole)
    proc = _train(cut, wait=False)
    deadline = time.monotonic() + 300
    while not (cut / "checkpoints" / "step-9").is_dir():  # after a checkpoint holding a replay snapshot
        assert time.monotonic() < deadline, "no checkpoint appeared"
        try:  # wait on the process itself between looks (it must not end before the checkpoint)
            proc.wait(timeout=0.05)
            raise AssertionError(f"training ended before its checkpoint: {proc.stdout.read().decode()[-2000:]}")
        except subprocess.TimeoutExpired:
            pass
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    resumed = _train(cut, "--resume", str(cut)).text
    a = load_file(str(whole / "checkpoints" / "step-12" / "weights.safetensors"))
    b = load_file(str(cut / "checkpoints" / "step-12" / "weights.safetensors"))
    where = [line for line in resumed.splitlines() if line.startswith("resumed from")]
    assert a.keys() == b.keys()
    differ = {k: float((a[k] - b[k]).abs().max()) for k in a if not torch.equal(a[k], b[k])}
    assert not differ, f"{where}: step-12 weights differ (max |difference| per tensor): {differ}"
    sa = json.loads((whole / "checkpoints" / "step-12" / "state.json").read_text())
    sb = json.loads((cut / "checkpoints" / "step-12" / "state.json").read_text())
    assert {k: sa[k] for k in ("step", "version", "updates", "episodes")} == \
           {k: sb[k] for k in ("step", "version", "updates", "episodes")}
    from vlndist.replay import RecurrentReplay

    ra, rb = RecurrentReplay(1), RecurrentReplay(1)
    ra.load_snapshot(whole / "checkpoints" / "step-12" / "replay.msgpack")
    rb.load_snapshot(cut / "checkpoints" / "step-12" / "replay.msgpack")
    assert ra.size == rb.size and ra.size.demo_episodes == 8
    # DAgger trains on the aggregated dataset, the replay: it holds the 3 DAgger updates' 3 x 8 labelled
    # episodes as well as the 6 SAC updates' 6 x 8
    assert ra.size.episodes - ra.size.demo_episodes == (3 + 6) * 8
    assert list(ra.records()) == list(rb.records()) and list(ra.records(demo=True)) == list(rb.records(demo=True))
    assert json.loads((whole / "eval" / "val_seen" / "metrics.json").read_text()) == \
           json.loads((cut / "eval" / "val_seen" / "metrics.json").read_text())
    import mlflow

    client = mlflow.tracking.MlflowClient(f"sqlite:///{cut / 'mlflow' / 'mlflow.db'}")
    runs = client.search_runs([client.get_experiment_by_name("smoke").experiment_id])
    assert len(runs) == 1 and runs[0].info.status == "FINISHED"  # the resumed training continued its run


def test_corrupt_checkpoint_falls_back_to_the_previous_one(tmp_path):
    from learner.checkpoint import load_checkpoint

    root = tmp_path / "run" / "checkpoints"
    with pytest.raises(FileNotFoundError, match="no readable checkpoint"):
        load_checkpoint(tmp_path / "run")
    from safetensors.torch import save_file

    for step in (3, 6):
        d = root / f"step-{step}"
        d.mkdir(parents=True)
        save_file({"w": torch.ones(2) * step}, str(d / "weights.safetensors"))
        torch.save({"state": {}, "param_groups": []}, d / "optimizer.pt")
        (d / "state.json").write_text(json.dumps({"format": "vlndist-checkpoint-1", "step": step}))
    (root / "step-6" / "weights.safetensors").write_bytes(b"truncated")
    d, meta = load_checkpoint(tmp_path / "run")
    assert d.name == "step-3" and meta["step"] == 3 and torch.equal(meta["weights"]["w"], torch.ones(2) * 3)
