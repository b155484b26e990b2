"""``vlndist eval``: a trained policy on a split, under a chosen protocol, with the tables and the pictures.

    vlndist eval (--checkpoint RUN | --model-uri URI) [--data DIR] --split S
                 [--action-space tree|panoramic] [--tree-k K] [--forced-errors K [--no-forced-return]]
                 [--limit N] [--sweep] [--out OUT]

Prints the standard table (SR, NE, TL, SPL, OSR, nDTW, SDTW, CLS) with the tree paper's #BT, identified-path
nDTW and delta nDTW per correction and the DAgger paper's repeated-error, get-back and back-to-previous
rates, and writes into OUT (default ``RUN/eval/<split>-<time>``):

- ``metrics.json``: the pooled summary (the keys of ``vlndist.metrics.pool``, one JSON object, as training
  writes it); ``results.json``: the trajectories in the standard results format, which ``vlndist eval-file``
  scores to the same eight standard metrics; ``eval.json``: what was evaluated and how (source, data,
  split, env protocol, sweeps, wall time);
- ``episode-<instr_id>.png``: a few episodes from above (the most-backtracking ones first); with a known
  MLflow run, ``learning_curves.png``; with ``--sweep``, ``forced_errors.png`` (SR against k forced
  error-and-correction steps) and, in the tree space, ``tree_k.png`` (SR and TL against the filter k).

When the MLflow run the policy came from is known (a run directory's own SQLite store, or the run behind a
registered / logged model), the pictures and metrics.json are logged as artifacts of that run under
``eval/<OUT name>/`` and the metrics as ``evalcli/<split>/<protocol>/<key>``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from . import metrics
from .data import DataDir
from .evaluation import json_summary, score_results, write_results

FORCED_ERROR_KS = (0, 1, 2, 3)
TREE_KS = (1, 3, 5, "all")
ANALYSIS_KEYS = ("backtracks", "identified_ndtw", "delta_ndtw", "repeated_error_rate", "get_back_rate",
                 "back_to_previous_rate")


# --- where the policy, its data and its MLflow run are --------------------------------------------------
@dataclass
class Source:
    """A policy to evaluate: its saved directory, the data directory, and (when known) the run directory and
    the MLflow run it belongs to."""

    label: str
    policy_dir: Path
    data_dir: Path
    run_dir: Path | None = None
    tracking_uri: str | None = None
    run_id: str | None = None


def _run_id_of_run_dir(run: Path, tracking_uri: str | None) -> str | None:
    """The run's MLflow id: its newest checkpoint's ``mlflow_run_id``; else the store's run named like the
    directory (training names its MLflow run after it); else the source run of ``model_uri.txt``."""
    from .serve.loading import _run_id

    rid = _run_id(run)
    if rid or not tracking_uri:
        return rid
    try:
        from mlflow import MlflowClient

        client = MlflowClient(tracking_uri=tracking_uri)
        exps = [e.experiment_id for e in client.search_experiments()]
        if exps:
            runs = client.search_runs(exps, filter_string=f"attributes.run_name = '{run.name}'",
                                      order_by=["attributes.start_time DESC"], max_results=1)
            if runs:
                return runs[0].info.run_id
        uri_file = run / "model_uri.txt"
        if uri_file.is_file():
            return _model_uri_run(uri_file.read_text().strip(), tracking_uri)
    except Exception as e:  # a store we cannot read: evaluate anyway, say that nothing is logged
        print(f"vlndist: warning: cannot read the MLflow store {tracking_uri}: {e}", file=sys.stderr)
    return None


def _model_uri_run(uri: str, tracking_uri: str | None) -> str | None:
    """The MLflow run that logged the model at ``uri`` (registry ``models:/NAME@ALIAS`` / ``models:/NAME/V``,
    or a logged model ``models:/m-<id>``), None when it cannot be told."""
    from .serve.loading import _registry_info

    info = _registry_info(uri)
    if info.get("run_id"):
        return info["run_id"]
    if uri.startswith("models:/m-"):
        try:
            from mlflow import MlflowClient

            return MlflowClient(tracking_uri=tracking_uri).get_logged_model(uri.split("/", 1)[1]).source_run_id
        except Exception:
            return None
    if uri.startswith("runs:/"):
        return uri.split("/")[1] or None
    return None


def resolve_source(checkpoint: str | None = None, model_uri: str | None = None, data: str | None = None,
                   download_dir: str | None = None) -> Source:
    """Exactly one of ``checkpoint`` (a run directory) / ``model_uri`` (an MLflow model URI). ``data``
    overrides the data directory the run's ``config.yaml`` names; with a model URI whose artifacts carry no
    config it is required."""
    from .serve.loading import _config_data, _policy_dir, download_model

    if (checkpoint is None) == (model_uri is None):
        raise ValueError("give exactly one of --checkpoint RUN or --model-uri URI")
    if checkpoint is not None:
        root = Path(checkpoint).expanduser().resolve()
        if not root.is_dir():
            raise FileNotFoundError(f"--checkpoint {checkpoint}: no such run directory")
        policy_dir = _policy_dir(root, f"--checkpoint {checkpoint}")
        db = root / "mlflow" / "mlflow.db"
        tracking = f"sqlite:///{db}" if db.is_file() else os.environ.get("MLFLOW_TRACKING_URI")
        run_dir, label = root, str(root)
        run_id = _run_id_of_run_dir(root, tracking)
    else:
        import mlflow

        root = download_model(model_uri, download_dir)
        policy_dir = _policy_dir(root, f"--model-uri {model_uri}")
        tracking = mlflow.get_tracking_uri()
        run_dir, label = None, model_uri
        run_id = _model_uri_run(model_uri, tracking)
    data_dir = Path(data).expanduser().resolve() if data else _config_data(
        policy_dir.parent if policy_dir != root else root)
    if data_dir is None:
        raise ValueError(f"{label}: no data directory in its config.yaml; pass --data DIR")
    if not (data_dir / "connectivity").is_dir():
        raise FileNotFoundError(f"data directory {data_dir}: no connectivity/ folder")
    return Source(label, policy_dir, data_dir, run_dir, tracking, run_id)


# --- running a policy on a split ---------------------------------------------------------------------------
@dataclass
class EvalResult:
    split: str
    env: dict  # the EnvConfig fields the episodes were run under
    summary: dict
    trajectories: dict  # instr_id -> viewpoint ids
    wall_s: float
    n: int = 0
    extra: dict = field(default_factory=dict)


class PolicyEvaluator:
    """A saved policy loaded once, evaluated greedily under any protocol (env options) on any split."""

    def __init__(self, policy_dir: Path, data_dir: Path, batch: int = 64, seed: int = 0):
        from .models import load_policy

        self.policy, self.vocab, self.meta = load_policy(policy_dir)
        self.data_dir = Path(data_dir)
        self.data = DataDir(self.data_dir)
        self.batch, self.seed = batch, seed
        self.env_options = dict(self.meta.get("env") or {})
        self.feature_options = self.meta.get("feature_options") or {}

    def env_config(self, **overrides):
        from .env.config import EnvConfig

        options = {**self.env_options, **{k: v for k, v in overrides.items() if v is not None}}
        return EnvConfig.from_kwargs(**options).replace(full_metrics=True, shuffle=False)

    def episodes(self, split: str, limit: int = 0) -> list:
        eps = self.data.episodes(split)  # an unknown split is a DataError naming the available ones
        if not eps:
            raise ValueError(f"split {split!r} has no instructions")
        if any(e.distance is None for e in eps):
            raise ValueError(f"split {split!r} has no gold paths (a test split): it cannot be scored")
        return eps[:limit] if limit else eps

    def run(self, split: str, limit: int = 0, **env_overrides) -> EvalResult:
        from actors.evaluator import evaluate_split
        from actors.rollout import RolloutWorker

        env = self.env_config(**env_overrides)
        eps = self.episodes(split, limit)
        t = time.perf_counter()
        worker = RolloutWorker(self.data_dir, eps, min(self.batch, len(eps)), env, self.meta["model"],
                               self.meta["config"], self.vocab, self.feature_options, seed=self.seed)
        worker.set_weights(self.policy.state_dict(), int(self.meta.get("update", 0) or 0))
        summary, trajectories = evaluate_split(worker)
        return EvalResult(split, asdict(env), summary, trajectories, time.perf_counter() - t, len(eps))


def protocol_tag(env: dict) -> str:
    """A short name of the protocol for MLflow keys: ``tree-k5``, ``panoramic-fe2``, ``tree-k5-fe2-noreturn``."""
    tag = env["action_space"] + (f"-k{env['tree_k']}" if env["action_space"] == "tree" else "")
    if env.get("forced_errors"):
        tag += f"-fe{env['forced_errors']}" + ("" if env.get("forced_return", True) else "-noreturn")
    return tag


# --- pictures -------------------------------------------------------------------------------------------
def _world_rooms(data_dir: Path) -> dict:
    """scan -> room records of a synthetic world (empty for real data)."""
    path = data_dir / "world.json"
    if not path.is_file():
        return {}
    try:
        world = json.loads(path.read_text())
        return {s: v.get("rooms", []) for s, v in world.get("scans", {}).items()}
    except (OSError, ValueError, AttributeError):
        return {}


def pick_episodes(records: list[dict], n: int) -> list[dict]:
    """Episodes worth a picture: the most backtracks first (deprecated branches to see), then a mix of a
    success and a failure; ties by instr_id so the choice is reproducible."""
    if n <= 0:
        return []
    by_bt = sorted(records, key=lambda r: (-r["backtracks"], r["instr_id"]))
    chosen = by_bt[: max(1, n - 2)]
    for want in (1.0, 0.0):
        if len(chosen) >= n:
            break
        rest = [r for r in sorted(records, key=lambda r: r["instr_id"]) if r["sr"] == want and r not in chosen]
        if rest:
            chosen.append(rest[0])
    for r in by_bt:
        if len(chosen) >= n:
            break
        if r not in chosen:
            chosen.append(r)
    return chosen


def episode_pictures(data: DataDir, split: str, trajectories: dict, records: list[dict], out: Path,
                     n: int = 3) -> list[Path]:
    from . import plots

    episodes = {e.instr_id: e for e in data.episodes(split)}
    rooms = _world_rooms(data.root)
    paths = []
    for rec in pick_episodes(records, n):
        ep = episodes[rec["instr_id"]]
        scan, gold = data.resolve(ep)
        walk = [scan.index[v] for v in trajectories[ep.instr_id]]
        title = (f"{ep.instr_id} ({ep.scan})  SR {rec['sr']:.0f}  NE {rec['ne']:.2f} m  TL {rec['tl']:.1f} m  "
                 f"#BT {rec['backtracks']}  nDTW {rec['ndtw']:.2f}  identified nDTW {rec['identified_ndtw']:.2f}")
        safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in ep.instr_id)
        paths.append(plots.episode_figure(out / f"episode-{safe}.png", scan, gold, walk, title=title,
                                          instruction=ep.instruction, rooms=rooms.get(ep.scan),
                                          success=bool(rec["sr"])))
    return paths


# --- MLflow ----------------------------------------------------------------------------------------------
def log_to_mlflow(source: Source, out: Path, result: EvalResult, step: int = 0) -> str | None:
    """Artifacts (pictures, metrics.json, eval.json) and metrics of ``result`` on the source's MLflow run.
    Returns the run id logged to, None when none is known."""
    if not (source.tracking_uri and source.run_id):
        return None
    from mlflow import MlflowClient
    from mlflow.entities import Metric

    client = MlflowClient(tracking_uri=source.tracking_uri)
    sub = f"eval/{out.name}"
    for p in sorted(out.iterdir()):
        if p.suffix in (".png",) or p.name in ("metrics.json", "eval.json"):
            client.log_artifact(source.run_id, str(p), sub)
    tag = protocol_tag(result.env)
    now = int(time.time() * 1000)
    values = [Metric(f"evalcli/{result.split}/{tag}/{k}", float(v), now, step)
              for k in metrics.STANDARD_KEYS + ANALYSIS_KEYS
              if isinstance((v := result.summary.get(k)), (int, float)) and v == v and abs(v) != float("inf")]
    if values:
        client.log_batch(source.run_id, metrics=values)
    return source.run_id


# --- the command --------------------------------------------------------------------------------------------
def _default_out(source: Source, split: str) -> Path:
    base = source.run_dir / "eval" if source.run_dir else Path(os.environ.get("VLNDIST_RUNS") or "runs") / "eval"
    out = base / f"{split}-{time.strftime('%Y%m%d-%H%M%S')}"
    i = 1
    while out.exists():  # two evaluations in one second
        out = base / f"{split}-{time.strftime('%Y%m%d-%H%M%S')}-{i}"
        i += 1
    return out.resolve()


def _tree_k(text: str):
    if text == "all":
        return "all"
    try:
        return _nonneg(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected an int >= 0 or 'all', got {text!r}") from None


def _nonneg(text: str) -> int:
    try:
        k = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an int >= 0, got {text!r}") from None
    if k < 0:
        raise argparse.ArgumentTypeError(f"expected an int >= 0, got {text!r}")
    return k


def run_eval(args) -> int:
    """Evaluate a trained policy on a split; print the table; write metrics.json, results.json, eval.json and
    the pictures (see ``vlndist eval --help``)."""
    if args.no_forced_return and not args.forced_errors:
        raise ValueError("--no-forced-return only applies with --forced-errors K (K >= 1)")
    source = resolve_source(args.checkpoint, args.model_uri, args.data)
    ev = PolicyEvaluator(source.policy_dir, source.data_dir, batch=args.batch, seed=args.seed)
    ev.episodes(args.split)  # fail on a bad split before any work
    protocol = {"action_space": args.action_space, "tree_k": args.tree_k, "forced_errors": args.forced_errors,
                "forced_return": False if args.no_forced_return else None}
    ev.env_config(**protocol)  # fail on a bad protocol before any work
    out = Path(args.out).expanduser().resolve() if args.out else _default_out(source, args.split)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    result = ev.run(args.split, args.limit, **protocol)
    env = result.env
    print(f"{source.label}: {ev.meta['model']} on {args.split} ({result.n} instructions), "
          f"{protocol_tag(env)}, max_steps {env['max_steps']}, {result.wall_s:.1f} s")
    print(metrics.format_table(result.summary))

    (out / "metrics.json").write_text(json_summary(result.summary) + "\n")
    write_results(out / "results.json", result.trajectories)
    _, records = score_results(ev.data, args.split, result.trajectories, str(out / "results.json"),
                               allow_missing=bool(args.limit))
    pictures = episode_pictures(ev.data, args.split, result.trajectories, records, out, args.pictures)
    from . import plots

    sweeps = {}
    if args.sweep:
        sweeps = run_sweeps(ev, args.split, protocol, out, args.sweep_limit or args.limit, title=source.label)
        pictures += [out / f"{name}.png" for name in sweeps]
    if source.tracking_uri and source.run_id:
        try:
            history = plots.mlflow_history(source.tracking_uri, source.run_id)
            if history:
                pictures.append(plots.learning_curves(out / "learning_curves.png", history,
                                                      title=f"{source.label} (MLflow run {source.run_id})"))
        except Exception as e:
            print(f"vlndist: warning: no learning curves ({type(e).__name__}: {e})", file=sys.stderr)
    info = {"source": source.label, "policy": str(source.policy_dir), "data": str(source.data_dir),
            "split": args.split, "model": ev.meta["model"], "env": env, "limit": args.limit, "seed": args.seed,
            "n": result.n, "wall_s": round(time.perf_counter() - t0, 2), "mlflow_run_id": source.run_id,
            "pictures": [p.name for p in pictures], "sweeps": sweeps, "time": time.strftime("%Y-%m-%dT%H:%M:%S")}
    (out / "eval.json").write_text(json.dumps(info, indent=1) + "\n")
    logged = None
    try:
        logged = log_to_mlflow(source, out, result, step=int(ev.meta.get("update", 0) or 0))
    except Exception as e:  # the files are written; a store we cannot write to loses nothing of them
        print(f"vlndist: warning: not logged to MLflow ({type(e).__name__}: {e})", file=sys.stderr)
    print(f"wrote {out}/ (metrics.json, results.json, eval.json, {len(pictures)} pictures)"
          + (f"; logged to MLflow run {logged}" if logged else "; no MLflow run known: nothing logged"))
    return 0


def run_sweeps(ev: PolicyEvaluator, split: str, protocol: dict, out: Path, limit: int = 0,
               forced_ks=FORCED_ERROR_KS, tree_ks=TREE_KS, title: str = "") -> dict:
    """SR under k forced errors (k in ``forced_ks``) and, in the tree space, SR and TL for each filter k;
    writes forced_errors.png / tree_k.png; returns {name: {"k": [...], "sr": [...], "tl": [...]}}."""
    from . import plots

    base = {k: v for k, v in protocol.items() if k not in ("forced_errors", "forced_return", "tree_k")}
    sweeps = {}
    rows = [ev.run(split, limit, **base, tree_k=protocol.get("tree_k"), forced_errors=k,
                   forced_return=protocol.get("forced_return")) for k in forced_ks]
    sweeps["forced_errors"] = {"k": list(forced_ks), "sr": [r.summary["sr"] for r in rows],
                               "tl": [r.summary["tl"] for r in rows]}
    plots.forced_error_curve(out / "forced_errors.png", forced_ks, {ev.meta["model"]: sweeps["forced_errors"]["sr"]},
                             title=f"SR under forced errors: {title}")
    if ev.env_config(**base).action_space == "tree":
        rows = [ev.run(split, limit, **base, tree_k=k) for k in tree_ks]
        sweeps["tree_k"] = {"k": list(tree_ks), "sr": [r.summary["sr"] for r in rows],
                            "tl": [r.summary["tl"] for r in rows]}
        plots.tree_k_curve(out / "tree_k.png", tree_ks, sweeps["tree_k"]["sr"], sweeps["tree_k"]["tl"],
                           title=f"SR and TL against k: {title}")
    for name, s in sweeps.items():
        print(f"{name}: " + "  ".join(f"k={k}: SR {sr:.3f} TL {tl:.2f}" for k, sr, tl in zip(s["k"], s["sr"], s["tl"])))
    return sweeps


def add_eval_parser(subparsers) -> argparse.ArgumentParser:
    """The ``eval`` subcommand on an ``add_subparsers()`` object (vlndist/cli.py wires it in)."""
    e = subparsers.add_parser("eval", help="evaluate a trained policy on a split: tables, results, pictures",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_arguments(e)
    return e


def _add_arguments(e: argparse.ArgumentParser) -> None:
    src = e.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", metavar="RUN", help="a run directory written by vlndist train")
    src.add_argument("--model-uri", metavar="URI", help="an MLflow model, e.g. models:/NAME@ALIAS")
    e.add_argument("--data", help="the data directory (default: the run's own; needed with --model-uri "
                                  "when its artifacts carry no config.yaml)")
    e.add_argument("--split", required=True)
    e.add_argument("--action-space", choices=("tree", "panoramic"), help="default: the one trained in")
    e.add_argument("--tree-k", type=_tree_k, help="dynamic filtering k of the tree space (int or 'all')")
    e.add_argument("--forced-errors", type=_nonneg, default=0, metavar="K",
                   help="force K error steps (and, unless --no-forced-return, K correction steps) at the start")
    e.add_argument("--no-forced-return", action="store_true", help="forced errors without the forced return")
    e.add_argument("--limit", type=_nonneg, default=0, metavar="N", help="only the first N instructions (0: all)")
    e.add_argument("--pictures", type=_nonneg, default=3, metavar="N", help="episode pictures (default: 3)")
    e.add_argument("--sweep", action="store_true",
                   help=f"also SR against k forced errors {FORCED_ERROR_KS} and SR/TL against the tree filter "
                        f"k {TREE_KS}: forced_errors.png, tree_k.png")
    e.add_argument("--sweep-limit", type=_nonneg, default=0, metavar="N",
                   help="instructions per sweep point (default: --limit)")
    e.add_argument("--seed", type=int, default=0, help="seed of the forced-error choices")
    e.add_argument("--batch", type=int, default=64, help="envs stepped together (default: %(default)s)")
    e.add_argument("--out", help="output directory (default: RUN/eval/<split>-<time>)")
    e.set_defaults(func=run_eval)


def main(argv: list[str] | None = None) -> int:
    """``python -m vlndist.evaluate ...``: the eval subcommand alone, with the CLI's error handling."""
    from .cli import main as cli_main

    return cli_main(["eval", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
