"""Closed-loop HTTP load on the policy server's ``POST /v1/act``: latency and throughput of the
uvicorn server and of Ray Serve, each with dynamic batching on and off, at several concurrencies.

    python -m benchmarks.serve_load [--requests 1500] [--duration 10] [--concurrency 1 8 32]
                                    [--only uvicorn|ray] [--checkpoint RUN] [--json] [--quick]

The policy is the quickstart's size (Tree-Transformer, hidden 64, 4 heads, 1 language + 2 cross layers,
ffn 128, feature_dim 128), built untrained and saved as a run directory on the default synthetic world
(``--checkpoint RUN`` serves a trained run instead). Each server runs in its own subprocess on a free
loopback port: ``vlndist serve --checkpoint RUN [--max-batch-size 1]`` for uvicorn, and for Ray Serve a
subprocess (this script with ``--_ray-server``) that starts a local Ray and ``serve.run``'s the application
of ``deploy/serve.yaml`` (its args, with ``checkpoint`` and ``max_batch_size`` replaced). Batching off is
``--max-batch-size 1`` / ``max_batch_size: 1``.

This process is the load generator: C threads, each with one keep-alive ``http.client`` connection, each
driving whole episodes of the val_seen split through ``/v1/act`` (a first call with the instruction, then
the returned ``state`` and the current viewpoint until ``done``, then the next episode): a closed loop,
every client waits for its answer before it sends the next request. Per level: a short unmeasured warm-up,
then at most ``--requests`` requests or ``--duration`` seconds, whichever comes first. Both servers run
torch with one intra-op thread by default (``--torch-threads``; deploy/serve.yaml's ``torch_threads: 1``):
on 2 cores shared with the load generator, torch's default of one thread per core oversubscribes them. Latency is measured
per request (send to parsed answer); requests/s is measured requests over the measured wall time; the mean
batch is decisions per policy forward from the server's ``/metrics`` over the measured phase. Before the
load, an in-process split of a call's server cost (env rebuilt and replayed vs the policy forward at
B = 1, 8, 32) is printed (``--no-split`` skips it).

Every process started here is stopped at the end, on errors and on Ctrl-C (Ray's own processes included:
the server subprocesses get their own process group, which is killed after a graceful shutdown).

``--quick``: the policy on the tiny synthetic world, concurrency 1 and 4, 30 requests or a second per level,
uvicorn with batching on and off, Ray Serve (a local Ray of 2 CPUs) with batching on.
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

if __package__:
    from . import harness
else:  # python benchmarks/serve_load.py: this folder, not the repository root, is on sys.path
    import harness

ROOT = harness.ROOT

QUICKSTART_MODEL = {"hidden": 64, "heads": 4, "language_layers": 1, "cross_layers": 2, "ffn": 128}
FEATURE_DIM = 128
ENV = {"action_space": "tree", "tree_k": 5, "reward": "tree_ndtw", "max_steps": 15}
READY = "SERVE_LOAD_READY"
TARGET_P99_MS = 50.0
TARGET_SPEEDUP = 2.0


# --- the policy under test -------------------------------------------------------------------------------
def make_run(out: Path, quick: bool = False) -> Path:
    """An untrained quickstart-size Tree-Transformer saved as a run directory on the default synthetic world
    (``quick``: on the tiny one)."""
    import torch
    import yaml

    from learner.config import TrainConfig
    from vlndist.data import DataDir
    from vlndist.data.tokenizer import Vocabulary
    from vlndist.models import build_policy

    config = TrainConfig(model="tree_transformer", model_config=dict(QUICKSTART_MODEL), feature_dim=FEATURE_DIM,
                         env=dict(ENV), synthetic=dict(harness.QUICK_WORLD) if quick else {})
    world = config.data_spec.resolve()
    data = DataDir(world)
    vocab = Vocabulary.build(e.instruction for e in data.episodes(config.train_split))
    feature_options = config.feature_spec.options(data, config.train_split)
    torch.manual_seed(0)
    policy = build_policy(config.model, config.model_config, len(vocab), FEATURE_DIM)
    out.mkdir(parents=True, exist_ok=True)
    policy.save(out / "policy", vocab, {"feature_options": feature_options, "env": dict(ENV), "update": 0})
    (out / "config.yaml").write_text(yaml.safe_dump({"name": "serve-load", "data": str(world),
                                                     "model": config.model, "model_config": config.model_config,
                                                     "feature_dim": FEATURE_DIM, "env": dict(ENV)}))
    return out


def run_episodes(run: Path, limit: int = 256) -> tuple[list[dict], dict]:
    """First-call bodies for /v1/act (val_seen episodes of the run's data) and a description of the run."""
    import yaml

    from vlndist.data import DataDir

    cfg = yaml.safe_load((run / "config.yaml").read_text()) or {}
    data = DataDir(Path(cfg["data"]))
    eps = data.episodes("val_seen")[:limit]
    bodies = [{"scan": e.scan, "viewpoint": e.start, "heading": float(e.heading), "instruction": e.instruction}
              for e in eps]
    return bodies, {"data": str(data.root), "model": cfg.get("model"), "model_config": cfg.get("model_config")}


def cost_split(run: Path, threads: int | None, steps: int = 3) -> dict:
    """In-process, one thread: what one /v1/act costs the server besides HTTP, in ms (best of 5 x 20):
    the one-slot env rebuilt and ``steps`` decisions replayed (what every call with a state does before
    the forward, on the event loop), and the policy forward per decision at B = 1, 8, 32."""
    import numpy as np
    import torch

    from vlndist.serve.engine import Decision
    from vlndist.serve.loading import load_engine

    if threads:
        torch.set_num_threads(threads)
    eng = load_engine(checkpoint=str(run))  # what `vlndist serve --checkpoint RUN` serves
    cfg = eng.env_config(None, None)
    eps = eng.data.episodes("val_seen")[:32]

    def best(fn, n=5, reps=20):
        times = []
        for _ in range(n):
            t = time.perf_counter()
            for _ in range(reps):
                fn()
            times.append((time.perf_counter() - t) / reps)
        return min(times) * 1000

    e = eps[0]  # actions of a walk that does not stop: the first valid non-STOP candidate each step
    env, actions = eng.start(e.scan, e.start, e.heading, cfg), []
    for _ in range(steps):
        stop = int(env.obs["stop_index"][0])
        moves = [int(i) for i in np.flatnonzero(env.obs["action_mask"][0]) if i != stop]
        if not moves:
            break
        actions.append(moves[0])
        env.step(np.array([moves[0]], dtype=np.int64))

    def replay():
        env = eng.start(e.scan, e.start, e.heading, cfg)
        for a in actions:
            env.step(np.array([a], dtype=np.int64))
        return eng.inputs(env.obs)
    out = {f"env_rebuild_replay_{len(actions)}_steps_ms": round(best(replay), 2)}
    rows = []
    for ep in eps:
        env = eng.start(ep.scan, ep.start, ep.heading, cfg)
        rows.append(Decision(eng.inputs(env.obs), eng.tokens(ep.instruction)))
    eng.decide(rows)
    for B in (1, 8, 32):
        out[f"forward_B{B}_ms_per_decision"] = round(best(lambda: eng.decide(rows[:B])) / B, 2)
    return out


# --- server subprocesses ---------------------------------------------------------------------------------
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServerProcess:
    """A server in its own subprocess and process group; ``stop()`` is graceful, then kills what is left."""

    def __init__(self, label: str, cmd: list[str], port: int, env: dict, log_dir: Path, startup_s: float):
        self.label, self.port, self.url = label, port, f"127.0.0.1:{port}"
        self.log_path = log_dir / f"{label.replace(' ', '_').replace('=', '')}.log"
        self.log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=self.log, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, start_new_session=True)
        self.pgid = self.proc.pid  # start_new_session: the child leads its own process group
        self.descendants: set[int] = set()
        try:
            self._wait_ready(startup_s)
        except BaseException:
            self.stop()
            raise

    def _tail(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-3000:]
        except OSError:
            return ""

    def _wait_ready(self, startup_s: float) -> None:
        deadline = time.time() + startup_s
        while time.time() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"{self.label}: the server exited ({self.proc.returncode}):\n{self._tail()}")
            try:
                conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=2)
                conn.request("GET", "/healthz")
                ok = conn.getresponse().status == 200
                conn.close()
                if ok:
                    self.record_descendants()
                    return
            except OSError:
                pass
            time.sleep(0.2)
        raise RuntimeError(f"{self.label}: not answering /healthz after {startup_s:.0f}s:\n{self._tail()}")

    def record_descendants(self) -> None:
        """Remember every process below the server (Ray's raylet, GCS, workers...) by pid, in case one of
        them leaves the process group."""
        try:
            import psutil

            self.descendants |= {p.pid for p in psutil.Process(self.proc.pid).children(recursive=True)}
        except Exception:
            pass

    def stop(self, grace_s: float = 30.0) -> None:
        """Graceful (SIGTERM, ``grace_s``), then SIGKILL to the process group and every recorded descendant.
        Ctrl-C is ignored meanwhile, so a second one cannot leave Ray's processes behind."""
        main = threading.current_thread() is threading.main_thread()
        saved = {s: signal.signal(s, signal.SIG_IGN) for s in (signal.SIGINT, signal.SIGTERM)} if main else {}
        try:
            self._stop(grace_s)
        finally:
            for s, h in saved.items():
                signal.signal(s, h)

    def _stop(self, grace_s: float) -> None:
        if self.proc.poll() is None:
            self.record_descendants()
            try:
                self.proc.send_signal(signal.SIGTERM)
                self.proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                pass
            except OSError:
                pass
        try:
            os.killpg(self.pgid, signal.SIGKILL)  # whatever is left in the server's own process group
        except (ProcessLookupError, PermissionError):
            pass
        try:
            import psutil

            for pid in self.descendants:
                try:
                    p = psutil.Process(pid)
                    p.kill()
                except psutil.Error:
                    pass
        except ImportError:
            pass
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            pass
        self.log.close()


def server_env() -> dict:
    env = dict(os.environ)
    env.pop("VLNDIST_API_TOKEN", None)  # no auth on the loopback benchmark
    env["VLNDIST_STATE_SECRET"] = secrets.token_hex(16)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    return env


def start_uvicorn(run: Path, batch: int, wait_ms: float, threads: int | None, log_dir: Path) -> ServerProcess:
    port = free_port()
    cmd = [sys.executable, "-m", "vlndist", "serve", "--checkpoint", str(run), "--port", str(port),
           "--max-batch-size", str(batch), "--batch-wait-ms", str(wait_ms), "--log-level", "warning"]
    if threads:
        cmd += ["--torch-threads", str(threads)]
    label = f"uvicorn batch={batch}"
    return ServerProcess(label, cmd, port, server_env(), log_dir, startup_s=120)


def start_ray(run: Path, batch: int, threads: int | None, log_dir: Path, num_cpus: int | None = None) -> ServerProcess:
    port = free_port()
    spec = {"checkpoint": str(run), "max_batch_size": batch, "port": port, "num_cpus": num_cpus}
    if threads:
        spec["torch_threads"] = threads
    cmd = [sys.executable, str(Path(__file__).resolve()), "--_ray-server", json.dumps(spec)]
    return ServerProcess(f"ray batch={batch}", cmd, port, server_env(), log_dir, startup_s=240)


def ray_server_main(spec: dict) -> int:
    """The Ray Serve subprocess: a local Ray, the application of deploy/serve.yaml, until SIGTERM/SIGINT."""
    import yaml

    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    cfg = yaml.safe_load((ROOT / "deploy" / "serve.yaml").read_text())
    app_spec = cfg["applications"][0]
    module, attr = app_spec["import_path"].split(":")
    args = {**app_spec.get("args", {}), "checkpoint": spec["checkpoint"], "max_batch_size": int(spec["max_batch_size"])}
    if spec.get("torch_threads"):
        args["torch_threads"] = int(spec["torch_threads"])
    import importlib

    import ray
    from ray import serve

    build_app = getattr(importlib.import_module(module), attr)
    ray.init(num_cpus=int(spec.get("num_cpus") or os.cpu_count() or 2), include_dashboard=False,
             log_to_driver=False, object_store_memory=256 * 1024 * 1024)
    try:
        serve.start(http_options={"host": cfg["http_options"].get("host", "127.0.0.1"), "port": int(spec["port"])})
        serve.run(build_app(args), name=app_spec["name"], route_prefix=app_spec.get("route_prefix", "/"))
        print(READY, json.dumps(args), flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        try:
            serve.shutdown()
        finally:
            ray.shutdown()
    return 0


# --- the load generator ----------------------------------------------------------------------------------
class Level:
    """One closed-loop measurement: ``concurrency`` clients until ``requests`` or ``duration`` is reached."""

    def __init__(self, port: int, bodies: list[dict], concurrency: int, requests: int, duration: float,
                 warmup_s: float, warmup_requests: int):
        self.port, self.bodies, self.c = port, bodies, concurrency
        self.max_requests, self.duration = requests, duration
        self.warmup_s, self.warmup_requests = warmup_s, warmup_requests
        self.lock = threading.Lock()
        self.started = 0  # measured requests issued
        self.warm_done = 0
        self.t_measure: float | None = None
        self.t_end: float | None = None
        self.latencies: list[float] = []
        self.done_at: list[float] = []
        self.errors: dict[str, int] = {}
        self.episodes = 0
        self.stop = threading.Event()

    def _admit(self) -> bool | None:
        """Before a request: None (stop), False (warm-up, not measured), True (measured)."""
        with self.lock:
            if self.stop.is_set():
                return None
            if self.t_measure is None:
                return False
            if self.started >= self.max_requests or time.perf_counter() >= self.t_end:
                self.stop.set()
                return None
            self.started += 1
            return True

    def _error(self, kind: str) -> None:
        with self.lock:
            self.errors[kind] = self.errors.get(kind, 0) + 1
            if sum(self.errors.values()) > 50:  # a broken server: give up on this level
                self.stop.set()

    def client(self, idx: int) -> None:
        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=60)
        ep = idx % len(self.bodies)
        body = self.bodies[ep]
        headers = {"Content-Type": "application/json", "Accept": "application/json"}
        while True:
            measured = self._admit()
            if measured is None:
                break
            data = json.dumps(body).encode()
            t0 = time.perf_counter()
            try:
                conn.request("POST", "/v1/act", data, headers)
                resp = conn.getresponse()
                raw = resp.read()
                status = resp.status
                answer = json.loads(raw) if status == 200 else None
            except (OSError, http.client.HTTPException, ValueError) as e:
                self._error(type(e).__name__)
                conn.close()
                conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=60)
                ep = (ep + self.c) % len(self.bodies)
                body = self.bodies[ep]
                continue
            t1 = time.perf_counter()
            if answer is None:
                self._error(f"http_{status}")
                ep = (ep + self.c) % len(self.bodies)
                body = self.bodies[ep]
                continue
            with self.lock:
                if measured:
                    self.latencies.append(t1 - t0)
                    self.done_at.append(t1)
                else:
                    self.warm_done += 1
                if answer["done"]:
                    self.episodes += measured
            if answer["done"]:
                ep = (ep + self.c) % len(self.bodies)
                body = self.bodies[ep]
            else:
                body = {"state": answer["state"], "viewpoint": answer["walk"][-1] if answer["walk"] else answer["viewpoint"]}
        conn.close()

    def run(self, metrics) -> dict:
        threads = [threading.Thread(target=self.client, args=(i,), daemon=True) for i in range(self.c)]
        for t in threads:
            t.start()
        t_warm = time.perf_counter()
        while time.perf_counter() - t_warm < self.warmup_s and self.warm_done < self.warmup_requests \
                and not self.stop.is_set():
            time.sleep(0.01)
        before = metrics()
        with self.lock:
            self.t_measure = time.perf_counter()
            self.t_end = self.t_measure + self.duration
        for t in threads:
            t.join(self.duration + 120)
        after = metrics()
        lat = sorted(self.latencies)
        n = len(lat)
        wall = (max(self.done_at) - self.t_measure) if n else float("nan")
        pct = (lambda q: lat[min(n - 1, int(round(q * (n - 1))))] * 1000) if n else (lambda q: float("nan"))
        forwards, decisions = after[0] - before[0], after[1] - before[1]
        return {"concurrency": self.c, "requests": n, "seconds": round(wall, 3),
                "p50_ms": round(pct(0.50), 2), "p99_ms": round(pct(0.99), 2),
                "mean_ms": round(sum(lat) / n * 1000, 2) if n else float("nan"),
                "rps": round(n / wall, 1) if n else 0.0,
                "mean_batch": round(decisions / forwards, 2) if forwards > 0 else None,
                "episodes": self.episodes, "errors": dict(self.errors)}


def scrape_batches(port: int):
    """(forwards, decisions) so far, from the server's /metrics (vlndist_batch_size histogram)."""
    def get() -> tuple[float, float]:
        try:
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
            conn.request("GET", "/metrics")
            text = conn.getresponse().read().decode()
            conn.close()
        except (OSError, http.client.HTTPException):
            return float("nan"), float("nan")
        vals = {}
        for line in text.splitlines():
            for name in ("vlndist_batch_size_count", "vlndist_batch_size_sum"):
                if line.startswith(name):
                    vals[name] = float(line.split()[-1])
        return vals.get("vlndist_batch_size_count", float("nan")), vals.get("vlndist_batch_size_sum", float("nan"))
    return get


# --- the report ------------------------------------------------------------------------------------------
def table(rows: list[dict]) -> str:
    cells = []
    for r in rows:
        batch = f"on (max {r['max_batch_size']})" if r["max_batch_size"] > 1 else "off (max 1)"
        mb = "-" if r["mean_batch"] is None else f"{r['mean_batch']:.2f}"
        cells.append([r["server"], batch, r["concurrency"], r["requests"], f"{r['p50_ms']:.1f}", f"{r['p99_ms']:.1f}",
                      f"{r['rps']:,.0f}", mb, sum(r["errors"].values())])
    return harness.table(["server", "batching", "concurrency", "requests", "p50 (ms)", "p99 (ms)", "requests/s",
                          "mean batch", "errors"], cells)


def verdicts(rows: list[dict]) -> list[str]:
    def find(server, batched, c):
        return next((r for r in rows if r["server"] == server and (r["max_batch_size"] > 1) == batched
                     and r["concurrency"] == c), None)
    out = []
    b8 = find("uvicorn", True, 8)
    if b8:
        ok = b8["p99_ms"] <= TARGET_P99_MS
        out.append(f"uvicorn, batching on, concurrency 8: p99 {b8['p99_ms']:.1f} ms (target <= {TARGET_P99_MS:.0f} ms): "
                   + ("met" if ok else "NOT met"))
    for server in ("uvicorn", "ray"):
        on, off = find(server, True, 32), find(server, False, 32)
        if on and off and off["rps"] > 0:
            ratio = on["rps"] / off["rps"]
            target = f" (target >= {TARGET_SPEEDUP:.0f}x): " + ("met" if ratio >= TARGET_SPEEDUP else "NOT met") \
                if server == "uvicorn" else " (no target)"
            out.append(f"{server}, concurrency 32: batching on {on['rps']:,.0f} req/s / off {off['rps']:,.0f} req/s "
                       f"= {ratio:.2f}x{target}")
    return out


def main(argv=None) -> int:
    ap = harness.parser("Closed-loop HTTP load on POST /v1/act: uvicorn and Ray Serve, batching on and off, at "
                        "several concurrencies (see the module docstring).")
    ap.add_argument("--requests", type=int, default=1500, help="measured requests per level (default %(default)s)")
    ap.add_argument("--duration", type=float, default=10.0, help="cap on a level's measured seconds (default %(default)s)")
    ap.add_argument("--warmup", type=float, default=1.5, help="unmeasured warm-up seconds per level (default %(default)s)")
    ap.add_argument("--concurrency", type=int, nargs="+", default=[1, 8, 32])
    ap.add_argument("--only", choices=("uvicorn", "ray"), help="one server kind only")
    ap.add_argument("--checkpoint", metavar="RUN", help="serve this run directory instead of the untrained quickstart-size policy")
    ap.add_argument("--max-batch-size", type=int, default=32, help="batching on: decisions per forward (default %(default)s)")
    ap.add_argument("--batch-wait-ms", type=float, default=2.0, help="uvicorn batch wait (Ray: serve.yaml's batch_wait_timeout_s)")
    ap.add_argument("--torch-threads", type=int, default=1,
                    help="torch intra-op threads in each server (default 1, as deploy/serve.yaml's torch_threads; "
                         "0: each server's own default)")
    ap.add_argument("--no-split", action="store_true", help="skip the in-process cost split (a few seconds)")
    ap.add_argument("--json", action="store_true", help="print the results as JSON instead of a table")
    ap.add_argument("--_ray-server", dest="ray_server", help=argparse.SUPPRESS)
    args = harness.parse(ap, argv, quick={"requests": 30, "duration": 1.0, "warmup": 0.3, "concurrency": [1, 4]})
    if args.ray_server:
        return ray_server_main(json.loads(args.ray_server))

    # SIGTERM (and SIGHUP) unwind like Ctrl-C, so the finally below stops every server
    def _raise(*_):
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, _raise)
    signal.signal(signal.SIGHUP, _raise)
    signal.signal(signal.SIGINT, signal.default_int_handler)  # also when started with SIGINT ignored (&, nohup)
    say = (lambda *a: print(*a, file=sys.stderr, flush=True)) if args.json else (lambda *a: print(*a, flush=True))

    servers: list[ServerProcess] = []
    rows: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="vlndist-serve-load-") as tmp:
        tmp = Path(tmp)
        t0 = time.time()
        try:
            run = Path(args.checkpoint).resolve() if args.checkpoint else make_run(tmp / "run", args.quick)
            bodies, info = run_episodes(run)
            say(f"policy: {run} ({info['model']} {info['model_config']}); data {info['data']}; "
                f"{len(bodies)} val_seen episodes; {os.cpu_count()} cores; server torch threads "
                f"{args.torch_threads or 'default'}")
            split = {} if args.no_split else cost_split(run, args.torch_threads or None)
            if split:
                say("in-process cost split (ms): " + ", ".join(f"{k} {v}" for k, v in split.items()))
            plan = []
            if args.only in (None, "uvicorn"):
                plan += [("uvicorn", args.max_batch_size), ("uvicorn", 1)]
            if args.only in (None, "ray"):
                plan += [("ray", args.max_batch_size)] + ([] if args.quick else [("ray", 1)])
                if args.quick:  # a Ray Serve start is most of a quick run: the other start adds no code path
                    say("--quick: Ray Serve with batching on only")
            for kind, batch in plan:
                ts = time.time()
                if kind == "uvicorn":
                    srv = start_uvicorn(run, batch, args.batch_wait_ms, args.torch_threads or None, tmp)
                else:
                    srv = start_ray(run, batch, args.torch_threads or None, tmp, num_cpus=2 if args.quick else None)
                servers.append(srv)
                say(f"{srv.label}: ready on {srv.url} in {time.time() - ts:.1f}s")
                try:
                    for c in args.concurrency:
                        level = Level(srv.port, bodies, c, args.requests, args.duration, args.warmup,
                                      warmup_requests=4 * c if args.quick else max(20, 4 * c))
                        r = {"server": kind, "max_batch_size": batch, **level.run(scrape_batches(srv.port))}
                        rows.append(r)
                        say(f"  c={c:3d}: {r['requests']} requests in {r['seconds']:.1f}s  p50 {r['p50_ms']:.1f} ms  "
                            f"p99 {r['p99_ms']:.1f} ms  {r['rps']:,.0f} req/s  mean batch {r['mean_batch']}  "
                            f"episodes {r['episodes']}  errors {r['errors'] or 0}")
                finally:
                    servers.remove(srv)
                    srv.stop()
        except KeyboardInterrupt:
            say("interrupted: stopping the servers")
            for srv in servers:
                srv.stop(grace_s=15)
            servers.clear()
            return 130
        finally:
            for srv in servers:
                srv.stop()
        say(f"total {time.time() - t0:.0f}s\n")
    if args.json:
        print(json.dumps({"rows": rows, "verdicts": verdicts(rows), "cores": os.cpu_count(),
                          "torch_threads": args.torch_threads or None, "cost_split": split,
                          "requests": args.requests, "duration": args.duration}, indent=1))
    else:
        print(table(rows))
        print()
        if split:
            print("in-process cost split (ms): " + ", ".join(f"{k} {v}" for k, v in split.items()))
        for line in verdicts(rows):
            print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
