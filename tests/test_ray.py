"""Distributed training on a local Ray: a short run logs to MLflow; a killed rollout worker is restarted
and counted; the run stops past max_worker_failures; a hung worker is killed after the sample timeout,
replaced and counted; a killed evaluator is replaced and its evaluation retried; the replay server restores
its snapshot after a restart and counts what it lost; the job entry point refuses relative paths in a job;
actors are fitted to the cluster's CPUs, and a config whose actors cannot fit fails at once naming both
numbers; and (slow) the real job API: ``ray start --head`` on loopback, ``ray job submit`` of the smoke config
as it is on 2 CPUs, SUCCEEDED, the MLflow run on disk; a driver killed after a checkpoint, resumed with
``--resume`` to the configured update count."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import mlflow
import numpy as np
import pytest

ray = pytest.importorskip("ray")

from actors.remote import make_replay_server, rollout_actor_name  # noqa: E402
from learner.config import load_config  # noqa: E402
from actors.pool import WorkerFailures  # noqa: E402
from actors.replay_client import RemoteReplay  # noqa: E402
from conftest import free_port  # noqa: E402
from learner.distributed import train_distributed  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# a handful of updates of each on-policy algorithm, small actors so that 2 workers + 1 evaluator fit 2 CPUs
SMALL = ["phases=[{algo: bc, updates: 4}, {algo: dagger, updates: 3}, {algo: reinforce, updates: 4}]",
         "eval_every=100", "checkpoint_every=5", "worker_cpus=0.5", "evaluator_cpus=0.5", "torch_threads=1",
         "eval_splits=[val_seen]", "time_budget_s=0"]  # fixed schedules: they end by update count on any machine


def mlflow_run(run_dir: Path, name: str = "smoke"):
    import mlflow

    client = mlflow.tracking.MlflowClient(f"sqlite:///{run_dir / 'mlflow' / 'mlflow.db'}")
    runs = client.search_runs([client.get_experiment_by_name(name).experiment_id])
    assert len(runs) == 1
    return client, runs[0]


def test_short_ray_run_logs_to_mlflow(local_ray, tmp_path):
    out = tmp_path / "run"
    # max_policy_lag=0: a fragment acted by any older version is dropped, which two pipelined workers produce
    config = load_config(ROOT / "configs" / "smoke.yaml", SMALL + ["max_policy_lag=0"])
    t = time.time()
    results = train_distributed(config, out, quiet=True)
    assert time.time() - t < 300  # it ends (about 40 s on two idle cores; the bound leaves room for a loaded machine)
    assert results["val_seen"]["n"] == 384 and 0.0 <= results["val_seen"]["sr"] <= 1.0
    client, run = mlflow_run(out)
    assert run.info.status == "FINISHED"
    m = run.data.metrics
    assert {"eval/val_seen/sr", "eval/val_seen/spl", "train/reinforce_loss", "train/grad_norm",
            "rollout/steps_per_s", "workers/restarts", "lag/dropped_fragments"} <= set(m)
    assert m["workers/restarts"] == 0 and m["rollout/steps_per_s"] > 0
    assert m["lag/dropped_fragments"] >= 1  # the lag bound was applied, and counted
    assert (out / "checkpoints" / "step-10" / "state.json").is_file()
    assert (out / "policy" / "weights.safetensors").is_file() and (out / "eval" / "val_seen" / "metrics.json").is_file()
    # the workers were shut down with the run: their names are free again
    with pytest.raises(ValueError):
        ray.get_actor(rollout_actor_name(out, 0))


def _kill_when_busy(name: str, done: threading.Event, report: dict) -> None:
    """Kill the named rollout worker once it has delivered a fragment (so mid-run), as ray.kill does."""
    deadline = time.time() + 240
    while time.time() < deadline and not done.is_set():
        try:
            actor = ray.get_actor(name)
            calls = ray.get(actor.info.remote(), timeout=30)["calls"]
            report["calls_seen"] = calls
            if calls < 1:
                done.wait(0.1)  # poll again shortly, or stop at once when the run has ended
            else:
                report["pid"] = ray.get(actor.info.remote(), timeout=30)["pid"]
                ray.kill(actor, no_restart=False)
                report["killed_at"] = time.time()
                report["run_still_going"] = not done.is_set()
                return
        except (ValueError, ray.exceptions.RayError):
            done.wait(0.2)  # the actor does not exist yet (or is restarting)


def test_killed_rollout_worker_is_restarted_and_counted(local_ray, tmp_path):
    out = tmp_path / "killed"
    # long enough (20 updates) that the kill, after the worker's first fragment, lands in the training loop
    config = load_config(ROOT / "configs" / "smoke.yaml",
                         SMALL + ["phases=[{algo: bc, updates: 8}, {algo: reinforce, updates: 12}]"])
    done, report = threading.Event(), {}
    killer = threading.Thread(target=_kill_when_busy, args=(rollout_actor_name(out, 0), done, report), daemon=True)
    killer.start()
    try:
        results = train_distributed(config, out, quiet=True)
    finally:
        done.set()
        killer.join(10)
    assert report.get("run_still_going"), f"the kill did not happen mid-run: {report}"
    assert results["val_seen"]["n"] == 384
    _, run = mlflow_run(out)
    assert run.info.status == "FINISHED"
    assert run.data.metrics["workers/restarts"] >= 1
    assert (out / "checkpoints" / "step-20").is_dir()  # the whole schedule ran


def test_run_stops_past_max_worker_failures(local_ray, tmp_path):
    out = tmp_path / "fails"
    # far more updates than the test waits for: the kill after worker 1's first fragment must land inside the
    # training loop (a kill while the final evaluation runs has no in-flight call to fail, and passes unseen);
    # the failure then stops the run within one collect call
    config = load_config(ROOT / "configs" / "smoke.yaml", SMALL + [
        "max_worker_failures=0", "phases=[{algo: bc, updates: 8}, {algo: reinforce, updates: 2000}]",
        "time_budget_s=600"])
    done, report = threading.Event(), {}
    killer = threading.Thread(target=_kill_when_busy, args=(rollout_actor_name(out, 1), done, report), daemon=True)
    killer.start()
    t = time.time()
    try:
        with pytest.raises(WorkerFailures, match="max_worker_failures=0"):
            train_distributed(config, out, quiet=True)
    except pytest.fail.Exception as e:
        raise AssertionError(f"{e}; the killer's report: {report}, after {time.time() - t:.0f} s") from None
    finally:
        done.set()
        killer.join(10)
    assert report.get("run_still_going"), report
    _, run = mlflow_run(out)
    assert run.info.status == "FAILED"


def test_a_worker_that_raises_is_restarted_fresh_and_counted_once(local_ray):
    from actors.pool import RolloutPool
    from actors.remote import make_rollout_actor
    from actors.rollout import WorkerSpec
    from vlndist.data import DataDir
    from vlndist.data.tokenizer import Vocabulary

    config = load_config(ROOT / "configs" / "smoke.yaml", SMALL)
    data_dir = config.data_spec.resolve()
    data = DataDir(data_dir)
    vocab = Vocabulary.build(e.instruction for e in data.episodes(config.train_split))
    spec = WorkerSpec.from_config(config, data_dir, vocab, config.feature_spec.options(data, config.train_split))
    spec = spec.replace(batch_size=4, env_config=config.env_config, seed=0)
    said = []
    pool = RolloutPool(lambda i, fresh=False: make_rollout_actor(spec, cpus=0.5, threads=1), 1, 3, said.append)
    try:
        pool.submit(0, (2, "sample", 0.0, 0, -1, []))
        _, first = pool.next(180)
        pool.submit(0, (2, "no-such-mode", 0.0, 0, -1, []))  # RolloutWorker.run raises ValueError
        assert pool.next(180) == (0, None) and pool.restarts == 1
        assert any("no-such-mode" in m and "1/3 failures" in m for m in said), said
        assert "replaced by a new actor" in said[-1]
        pool.submit(0, (2, "sample", 0.0, 0, -1, []))
        while True:  # calls made while Ray brings the process back are refused, and not counted again
            _, frag = pool.next(180)
            if frag is not None:
                break
            pool.submit(0, (2, "sample", 0.0, 0, -1, []))
        assert frag.incarnation != first.incarnation and frag.meta["pid"] != first.meta["pid"]
        assert pool.restarts == 1 and len(frag.records) >= 2
    finally:
        pool.shutdown()


class FakePool:
    """RolloutPool's interface over a script of fragments (no Ray): what the Collector's filtering sees."""

    def __init__(self, fragments):
        self.fragments, self.actors, self.inflight, self.requests = list(fragments), [None, None], {}, []

    def submit(self, i, request):
        self.requests.append((i, request))
        self.inflight[len(self.requests)] = i

    def next(self, timeout):
        self.inflight.popitem()
        return 0, self.fragments.pop(0)


def test_collector_drops_fragments_past_the_policy_lag_and_of_old_phases(monkeypatch):
    from actors.remote import Fragment
    from actors.pool import Collector

    monkeypatch.setattr(ray, "put", lambda value: ("ref", value))
    recs = _records(12)

    def frag(version, tag, k):
        return Fragment(0, "inc", version, tag, "sample", recs[k:k + 2], [{"sr": 1.0}] * 2, 10, 0.1)

    counters = {"lag/dropped_fragments": 0, "lag/dropped_episodes": 0, "rollout/dropped_phase_fragments": 0}
    pool = FakePool([frag(9, 1, 0), frag(6, 1, 2), frag(3, 0, 4), frag(8, 1, 6), frag(10, 1, 8), frag(0, 2, 10)])
    c = Collector(pool, per_worker=2, max_policy_lag=2, counters=counters)
    c.publish(10, {"w": 1})
    c.start("sample", 0.0, tag=1)
    # both idle workers got a request for the newest version, its weights boxed by reference
    assert [(w, r[4], r[5]) for w, r in pool.requests] == [(0, 10, [("ref", {"w": 1})]), (1, 10, [("ref", {"w": 1})])]
    batch = c.gather(3, version=10)  # v9 kept; v6 is 4 versions behind; the tag-0 fragment is of an old phase
    assert [v for v, _, _ in batch] == [9, 9, 8]
    assert counters == {"lag/dropped_fragments": 1, "lag/dropped_episodes": 2, "rollout/dropped_phase_fragments": 1}
    batch = c.gather(1, version=11)  # the v8 episode left over is now 3 behind: dropped
    assert [v for v, _, _ in batch] == [10] and counters["lag/dropped_episodes"] == 3
    c.start("teacher", 0.0, tag=2)  # a new phase: the leftover v10 episode is discarded
    batch = c.gather(2, version=11)  # teacher data has no policy lag
    assert [v for v, _, _ in batch] == [0, 0] and counters["lag/dropped_fragments"] == 1
    assert c.episodes_done == 12 and c.steps_per_s() > 0


def _records(n: int, seed: int = 0):
    sys.path.insert(0, str(ROOT / "tests"))
    from test_replay import make_record

    rng = np.random.default_rng(seed)
    return [make_record(rng, episode=i, priority=1.0) for i in range(n)]


def _wait_restarted(actor, old: str, timeout: float = 30.0) -> dict:
    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            st = ray.get(actor.status.remote(), timeout=10)
            if st["incarnation"] != old:
                return st
        except ray.exceptions.RayError:
            pass
        time.sleep(0.2)
    raise AssertionError("the replay server did not come back")


def test_replay_server_restart_restores_its_snapshot(local_ray, tmp_path):
    recs = _records(8)
    server = make_replay_server({"capacity_steps": 10_000, "seed": 3}, str(tmp_path / "replay"))
    first = ray.get(server.extend.remote(recs[:5]))
    snap = ray.get(server.snapshot.remote())
    assert Path(snap).is_file()
    ray.get(server.extend.remote(recs[5:]))  # added after the snapshot: what a restart loses
    ray.kill(server, no_restart=False)
    st = _wait_restarted(server, first["incarnation"])
    assert st["episodes"] == 5 and st["steps"] == sum(r.steps for r in recs[:5])
    rec = ray.get(server.recovery.remote(sum(r.steps for r in recs), 8))
    assert rec["restored_from"] == snap
    assert rec["lost_episodes"] == 3 and rec["lost_steps"] == sum(r.steps for r in recs[5:])
    batch = ray.get(server.sample_episodes.remote(4))
    assert len(batch.records) == 4 and {r.instr_id for r in batch.records} <= {r.instr_id for r in recs[:5]}
    ray.kill(server)


def test_driver_notices_replay_restart_and_counts_the_loss(local_ray, tmp_path):
    recs = _records(9, seed=1)
    counters = {"replay/restarts": 0, "replay/lost_steps": 0, "replay/lost_episodes": 0}
    rr = RemoteReplay(lambda: make_replay_server({"capacity_steps": 10_000}, str(tmp_path / "r")), 3,
                      lambda *a: None, counters)
    st = rr.extend(recs[:4])
    rr.snapshot()
    rr.extend(recs[4:6])
    ray.kill(rr.actor, no_restart=False)
    _wait_restarted(rr.actor, st["incarnation"])  # restarted while idle: no call of the driver failed
    st = rr.extend(recs[6:])
    assert counters == {"replay/restarts": 1, "replay/lost_steps": sum(r.steps for r in recs[4:6]),
                        "replay/lost_episodes": 2}
    assert st["episodes"] == 4 + 3
    rr.shutdown()


SAC = ["phases=[{algo: bc, updates: 2}, {algo: sac, updates: 6}]", "demo_episodes=8", "demo_ratio=0.25",
       "checkpoint_every=3"]


def _kill_replay_after_snapshot(run: Path, done: threading.Event, report: dict) -> None:
    """Kill the run's replay server once it has written a snapshot and taken more episodes after it."""
    from actors.remote import replay_actor_name

    deadline = time.time() + 90
    while time.time() < deadline and not done.is_set():
        try:
            if list((run / "replay").glob("replay-*.msgpack")):
                actor = ray.get_actor(replay_actor_name(run))
                snap = ray.get(actor.stats.remote(), timeout=30)["added"]
                while ray.get(actor.stats.remote(), timeout=30)["added"] <= snap and not done.is_set():
                    time.sleep(0.1)
                ray.kill(actor, no_restart=False)
                report["run_still_going"] = not done.is_set()
                return
        except (ValueError, ray.exceptions.RayError):
            pass
        time.sleep(0.1)


def test_sac_run_survives_a_replay_restart_and_resumes(local_ray, tmp_path):
    out = tmp_path / "sac"
    config = load_config(ROOT / "configs" / "smoke.yaml", SMALL + SAC)
    done, report = threading.Event(), {}
    killer = threading.Thread(target=_kill_replay_after_snapshot, args=(out, done, report), daemon=True)
    killer.start()
    try:
        train_distributed(config, out, quiet=True)
    finally:
        done.set()
        killer.join(10)
    assert report.get("run_still_going"), report
    client, run = mlflow_run(out)
    m = run.data.metrics
    assert run.info.status == "FINISHED" and m["replay/restarts"] == 1
    assert m["replay/lost_episodes"] >= 1 and m["replay/lost_steps"] >= m["replay/lost_episodes"]
    # --resume with a longer schedule: continues the MLflow run from the step-6 checkpoint (its replay too)
    longer = load_config(ROOT / "configs" / "smoke.yaml",
                         SMALL + SAC + ["phases=[{algo: bc, updates: 2}, {algo: sac, updates: 8}]"])
    train_distributed(longer, out, resume=True, quiet=True)
    _, again = mlflow_run(out)
    assert again.info.run_id == run.info.run_id and again.info.status == "FINISHED"
    steps = [h.step for h in client.get_metric_history(run.info.run_id, "eval/val_seen/sr")]
    assert max(steps) == 10
    assert (out / "checkpoints" / "step-9" / "replay.msgpack").is_file()


def test_entry_point_refuses_relative_run_dir_in_a_job(tmp_path):
    env = {**os.environ, "RAY_JOB_ID": "02000000"}
    env.pop("VLNDIST_RUNS", None)
    for extra, word in ((["--out", "runs/x"], "--out"), ([], "VLNDIST_RUNS")):
        p = subprocess.run([sys.executable, "-m", "learner", "--config", "configs/smoke.yaml", *extra],
                           cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
        assert p.returncode == 2 and word in p.stderr and "absolute" in p.stderr, p.stderr
    env["MLFLOW_TRACKING_URI"] = "sqlite:///mlflow.db"
    p = subprocess.run([sys.executable, "-m", "learner", "--config", "configs/smoke.yaml", "--out", str(tmp_path)],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "MLFLOW_TRACKING_URI" in p.stderr, p.stderr


# --- the real job API ------------------------------------------------------------------------------------
def _processes() -> dict[int, tuple[int, str]]:
    """pid -> (parent pid, command line) of every process, read from /proc (Linux)."""
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            stat = (d / "stat").read_text()
            ppid = int(stat[stat.rindex(")") + 2:].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        out[int(d.name)] = (ppid, cmd)
    return out


def cluster_pids(temp_dir: str) -> set[int]:
    """The processes of the Ray cluster whose temp dir is ``temp_dir``: those naming it on their command line
    (gcs_server, raylet, dashboard, monitors) and all their descendants (the worker processes)."""
    procs = _processes()
    found = {pid for pid, (_, cmd) in procs.items() if temp_dir in cmd}
    grew = True
    while grew:
        more = {pid for pid, (ppid, _) in procs.items() if ppid in found} - found
        found |= more
        grew = bool(more)
    return found - {os.getpid()}


def stop_pids(pids: set[int]) -> None:
    """SIGTERM these processes, then SIGKILL those still alive after 10 s."""
    for sig, wait in ((signal.SIGTERM, 10.0), (signal.SIGKILL, 5.0)):
        for pid in pids:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.time() + wait
        while time.time() < deadline and any(_alive(p) for p in pids):
            time.sleep(0.2)
        pids = {p for p in pids if _alive(p)}
        if not pids:
            return


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return state[state.rindex(")") + 2] != "Z"  # a zombie has exited (its parent has not reaped it yet)


@contextlib.contextmanager
def ray_head(num_cpus: int = 2):
    """``ray start --head --num-cpus N`` on loopback, every port taken from the free ones; yields (GCS address,
    dashboard URL, environment with this venv's ``ray`` first on PATH). Stops every process of the cluster."""
    port, dash = free_port(), free_port()
    temp_dir = tempfile.mkdtemp(prefix="vr", dir="/tmp")  # short: Ray's socket paths must fit 107 bytes
    bin_dir = Path(sys.executable).parent
    env = {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}"}
    env.pop("RAY_ADDRESS", None)
    start = subprocess.run([str(bin_dir / "ray"), "start", "--head", f"--port={port}", "--node-ip-address=127.0.0.1",
                            f"--num-cpus={num_cpus}", "--include-dashboard=true", f"--dashboard-port={dash}",
                            # every fixed default port taken from the pool too: another Ray on this machine
                            # (another user's, or this module's local_ray) holds the defaults
                            *[f"--{name}={free_port()}" for name in (
                                "dashboard-agent-listen-port", "dashboard-agent-grpc-port", "metrics-export-port",
                                "ray-client-server-port", "runtime-env-agent-port", "node-manager-port",
                                "object-manager-port")],
                            "--dashboard-host=127.0.0.1", f"--temp-dir={temp_dir}", "--disable-usage-stats"],
                           env=env, capture_output=True, text=True, timeout=120)
    pids = cluster_pids(temp_dir)
    try:
        assert start.returncode == 0, start.stdout + start.stderr
        yield f"127.0.0.1:{port}", f"http://127.0.0.1:{dash}", env
    finally:
        pids |= cluster_pids(temp_dir)
        stop_pids(pids)
    assert not cluster_pids(temp_dir), "cluster processes left running"
    shutil.rmtree(temp_dir, ignore_errors=True)


def submit_job(dashboard: str, env: dict, runtime_env: Path, args: list[str]) -> subprocess.CompletedProcess:
    """``ray job submit`` of ``python -m learner ARGS`` with this checkout as the working directory; waits for
    the job to end (at most 240 s)."""
    submit = [str(Path(sys.executable).parent / "ray"), "job", "submit", "--address", dashboard, "--working-dir", ".",
              "--runtime-env", str(runtime_env), "--", "python", "-m", "learner", *args]
    for _ in range(20):  # the head's job agent comes up a few seconds after `ray start` returns
        job = subprocess.run(submit, cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
        if "No available agent" not in job.stderr:
            return job
        time.sleep(2)
    return job


@pytest.mark.slow
def test_ray_job_submit_runs_the_learner(tmp_path):
    import yaml

    out = tmp_path / "job-run"
    runtime_env = yaml.safe_load((ROOT / "deploy" / "runtime_env.yaml").read_text())
    runtime_env.pop("pip", None)  # the test machine has the packages (and no network)
    runtime_env.setdefault("env_vars", {})["VLNDIST_CACHE"] = os.environ["VLNDIST_CACHE"]
    env_file = tmp_path / "runtime_env.yaml"
    env_file.write_text(yaml.safe_dump(runtime_env))
    with ray_head(num_cpus=2) as (_, dashboard, env):
        t = time.time()
        # the smoke config as it is: its 2 rollout workers and 1 evaluator are fitted to the head's 2 CPUs
        job = submit_job(dashboard, env, env_file, ["--config", "configs/smoke.yaml", "--out", str(out)])
        log = job.stdout[-3000:] + job.stderr[-3000:]
        assert job.returncode == 0 and "succeeded" in log.lower(), log
        assert "fitted to the cluster's 2 free CPUs): 2 rollout workers x 0.66 + 1 evaluator x 0.66" in job.stdout, log
        assert time.time() - t < 240
        from ray.job_submission import JobSubmissionClient

        jobs = JobSubmissionClient(dashboard).list_jobs()
        assert [j.status.value for j in jobs] == ["SUCCEEDED"]
        _, run = mlflow_run(out)
        assert run.info.status == "FINISHED" and "eval/val_seen/sr" in run.data.metrics
        assert (out / "mlflow" / "mlflow.db").is_file()


def test_cpus_are_fitted_to_the_cluster_unless_the_config_sets_them():
    from learner.distributed import ClusterTooSmall, fit_cpus

    smoke = ROOT / "configs" / "smoke.yaml"
    assert fit_cpus(load_config(smoke), 2.0) == (0.66, 0.66)  # 2 workers + 1 evaluator share 2 CPUs
    assert fit_cpus(load_config(smoke), 64.0) == (1.0, 1.0)  # at most what one torch thread uses
    assert fit_cpus(load_config(smoke, ["worker_threads=4"]), 64.0) == (4.0, 4.0)
    assert fit_cpus(load_config(smoke, ["worker_cpus=0.5"]), 2.0) == (0.5, 1.0)  # a number is used as it is
    assert fit_cpus(load_config(smoke, ["worker_cpus=0.8", "eval_splits=[val_seen, val_unseen]"]), 3.0) == (0.8, 0.7)
    with pytest.raises(ClusterTooSmall, match=r"need 3 CPUs, but the cluster has 2 CPUs free \(4 in all\)"):
        fit_cpus(load_config(smoke, ["worker_cpus=1", "evaluator_cpus=1"]), 2.0, 4.0)
    with pytest.raises(ClusterTooSmall, match=r"30 rollout workers .* need 3.1 CPUs \(at least 0.1 for each fitted"):
        fit_cpus(load_config(smoke, ["workers=30"]), 2.0)  # 2 / 31 = 0.06 CPUs each: too few


@pytest.mark.parametrize("sets, need", [(["worker_cpus=1", "evaluator_cpus=1"], "need 3 CPUs"),
                                        (["workers=2", "worker_cpus=1"], "need 2.1 CPUs")])
def test_a_config_that_cannot_fit_the_cluster_fails_at_once_naming_both_numbers(local_ray, tmp_path, sets, need):
    from learner.distributed import ClusterTooSmall

    config = load_config(ROOT / "configs" / "smoke.yaml", sets)
    t = time.time()
    # what it needs and what the cluster has (all its 2 CPUs, or fewer if a test's actors are still ending)
    has = r"but the cluster has (2 CPUs free|[\d.]+ CPUs free \(2 in all\))"
    with pytest.raises(ClusterTooSmall, match=rf"{need}.* {has}"):
        train_distributed(config, tmp_path / "run", quiet=True)
    assert time.time() - t < 60
    assert not (tmp_path / "run" / "mlflow").exists()  # stopped before anything trained or was tracked


def test_an_evaluator_that_cannot_be_placed_fails_in_bounded_time_naming_its_cpus(local_ray, tmp_path, monkeypatch):
    import learner.distributed as distributed

    monkeypatch.setattr(distributed, "STALL_S", 5.0)
    # CPUs taken by someone else after the run's start: the evaluator asks more than the cluster has free
    monkeypatch.setattr(distributed, "fit_cpus", lambda config, free, total=None: (0.5, 3.0))
    config = load_config(ROOT / "configs" / "smoke.yaml", SMALL + ["eval_every=2", "phases=[{algo: bc, updates: 2}]"])
    t = time.time()
    with pytest.raises(TimeoutError, match="evaluator of split 'val_seen' was not placed within 5 s.*evaluator_cpus=3"):
        train_distributed(config, tmp_path / "run", quiet=True)
    assert time.time() - t < 120
    _, run = mlflow_run(tmp_path / "run")
    assert run.info.status == "FAILED"


def test_a_hung_rollout_worker_is_killed_after_the_sample_timeout_replaced_and_counted(local_ray, tmp_path,
                                                                                        monkeypatch, capsys):
    import actors.remote as remote

    class HangsOnce(remote.RolloutActor):
        """Worker 0 as first made (not its replacement) hangs in its second collect call, alive."""

        def __init__(self, spec, *args):
            super().__init__(spec, *args)
            self.hangs = spec.worker_id == 0 and spec.seed < 1000  # a replacement's seed is seed + 1000 k

        def collect(self, *args):
            if self.hangs and self.calls == 1:
                time.sleep(600)
            return super().collect(*args)

    monkeypatch.setattr(remote, "RolloutActor", HangsOnce)  # what make_rollout_actor wraps
    out = tmp_path / "hung"
    config = load_config(ROOT / "configs" / "smoke.yaml", SMALL + [
        # long enough that the run outlasts the timeout on a fast machine too (the other worker alone can feed it)
        "sample_timeout_s=3", "phases=[{algo: bc, updates: 6}, {algo: reinforce, updates: 60}]"])
    t = time.time()
    train_distributed(config, out)
    assert time.time() - t < 240
    said = capsys.readouterr().out
    assert "rollout worker 0 failed (no fragment within sample_timeout_s=3 s: hung, killed)" in said, said[-3000:]
    assert "rollout worker 0 replaced by a new actor" in said
    _, run = mlflow_run(out)
    assert run.info.status == "FINISHED" and run.data.metrics["workers/restarts"] >= 1
    assert (out / "checkpoints" / "step-65").is_dir()  # the whole schedule ran (6 + 60 updates)


def _kill_evaluator(name: str, done: threading.Event, report: dict) -> None:
    """Kill the named evaluator (for good: no restart by Ray) shortly after it exists."""
    deadline = time.time() + 240
    while time.time() < deadline and not done.is_set():
        try:
            actor = ray.get_actor(name)
        except ValueError:
            done.wait(0.1)
            continue
        done.wait(0.5)  # building, or evaluating
        ray.kill(actor, no_restart=True)
        report["run_still_going"] = not done.is_set()
        return


def test_a_killed_evaluator_is_replaced_and_its_evaluation_retried(local_ray, tmp_path, capsys):
    from actors.remote import evaluator_actor_name

    out = tmp_path / "evaluator"
    config = load_config(ROOT / "configs" / "smoke.yaml", SMALL + ["eval_every=2", "eval_limit=64",
                                                                    "phases=[{algo: bc, updates: 6}]"])
    done, report = threading.Event(), {}
    killer = threading.Thread(target=_kill_evaluator, args=(evaluator_actor_name(out, "val_seen"), done, report),
                              daemon=True)
    killer.start()
    try:
        results = train_distributed(config, out)
    finally:
        done.set()
        killer.join(10)
    assert report.get("run_still_going"), report
    said = capsys.readouterr().out
    assert "evaluator of split 'val_seen' failed (" in said and "retrying the evaluation (2/3)" in said, said[-3000:]
    assert results["val_seen"]["n"] == 384
    _, run = mlflow_run(out)
    assert run.info.status == "FINISHED" and run.data.metrics["evaluators/restarts"] >= 1
    steps = [h.step for h in mlflow.tracking.MlflowClient(f"sqlite:///{out / 'mlflow' / 'mlflow.db'}")
             .get_metric_history(run.info.run_id, "eval/val_seen/sr")]
    assert {2, 4, 6} <= set(steps), steps  # every evaluation happened, the one on the killed evaluator retried


def alive_actors(address: str, prefix: str) -> list[str]:
    """The names starting with ``prefix`` of the live actors of the cluster at ``address`` (the state API)."""
    from ray.util.state import list_actors

    actors = list_actors(address=address, filters=[("state", "=", "ALIVE")], limit=10_000, timeout=30)
    return sorted(a.name for a in actors if (a.name or "").startswith(prefix))


@pytest.mark.slow
def test_a_killed_driver_is_resumed_with_resume_to_the_configured_update_count(tmp_path):
    out = tmp_path / "driver"
    with ray_head(num_cpus=2) as (address, dashboard, env):
        learner = [sys.executable, "-m", "learner", "--address", address, "--out", str(out)]
        # the smoke config, shorter: 6 updates, a checkpoint every 2
        shorter = ["phases=[{algo: bc, updates: 3}, {algo: reinforce, updates: 3}]", "checkpoint_every=2",
                   "eval_every=3", "eval_limit=64"]
        with (tmp_path / "first.log").open("w") as log:
            first = subprocess.Popen([*learner, "--config", "smoke", *[f"--set={s}" for s in shorter]], cwd=ROOT,
                                     env=env, stdout=log, stderr=subprocess.STDOUT)
            try:
                deadline = time.time() + 180
                while not (out / "checkpoints" / "step-2").is_dir() and first.poll() is None and time.time() < deadline:
                    time.sleep(0.1)
                prefix = f"vlndist:{out.name}:"  # the run's named actors (rollout workers, evaluator)
                running = alive_actors(dashboard, prefix)
            finally:
                first.send_signal(signal.SIGKILL)  # the learner dies mid-run, its Ray actors left to the cluster
                first.wait(30)
        said = (tmp_path / "first.log").read_text()
        assert (out / "checkpoints" / "step-2").is_dir() and first.returncode == -signal.SIGKILL, said[-3000:]
        assert not (out / "model_uri.txt").exists()  # killed before the end
        assert rollout_actor_name(out, 0) in running, running
        # the actors belong to the dead driver's job: Ray ends them, so none is left to hold CPUs or names
        deadline = time.time() + 60
        while (left := alive_actors(dashboard, prefix)) and time.time() < deadline:
            time.sleep(0.5)
        assert not left, f"actors outlived their driver: {left}"
        again = subprocess.run([*learner, "--resume"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
        said = again.stdout[-3000:] + again.stderr[-3000:]
        assert again.returncode == 0, said
        assert "resumed from" in again.stdout and "== smoke: best policy (selected on val_seen), 6 updates" in said
    client, run = mlflow_run(out)  # the killed run, continued and finished
    assert run.info.status == "FINISHED"
    assert max(h.step for h in client.get_metric_history(run.info.run_id, "eval/val_seen/sr")) == 6
    assert (out / "checkpoints" / "step-6").is_dir() and (out / "model_uri.txt").is_file()


def test_a_hung_replay_server_stops_the_run_in_bounded_time_naming_the_call(local_ray, monkeypatch):
    """A replay server that never answers: the driver's call fails after CALL_TIMEOUT_S with a message naming
    the call, instead of waiting forever."""
    import time

    from actors.pool import WorkerFailures
    from actors.replay_client import RemoteReplay

    @local_ray.remote(num_cpus=0)
    class Hung:
        def status(self):
            time.sleep(60)

    monkeypatch.setattr(RemoteReplay, "CALL_TIMEOUT_S", 1.0)
    replay = RemoteReplay(lambda: Hung.remote(), 1, print, {"replay/restarts": 0})
    t0 = time.time()
    with pytest.raises(WorkerFailures, match="did not answer status within 1 s"):
        replay._call("status")
    assert time.time() - t0 < 15
