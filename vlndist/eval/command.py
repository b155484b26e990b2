"""``vlndist eval``: a trained policy on a split, under a chosen protocol, with the tables and the pictures.

    vlndist eval (--checkpoint RUN | --model-uri URI) [--data DIR] --split S
                 [--action-space tree|panoramic] [--tree-k K] [--forced-errors K [--no-forced-return]]
                 [--limit N] [--sweep] [--per-house] [--failure-modes] [--out OUT]

Prints the standard table (SR, NE, TL, SPL, OSR, nDTW, SDTW, CLS) with the tree paper's #BT, identified-path
nDTW and delta nDTW per correction and the DAgger paper's repeated-error, get-back and back-to-previous
rates, and writes into OUT (default ``RUN/eval/<split>-<time>``):

- ``metrics.json``: the pooled summary (the keys of ``vlndist.metrics.pool``, one JSON object, as training
  writes it); ``results.json``: the trajectories in the standard results format, which ``vlndist eval-file``
  scores to the same eight standard metrics; ``eval.json``: what was evaluated and how (source, data,
  split, env protocol, sweeps, wall time);
- ``episode-<instr_id>.png``: a few episodes from above (the most-backtracking ones first); with a known
  MLflow run, ``learning_curves.png``; with ``--sweep``, ``forced_errors.png`` (SR against k forced
  error-and-correction steps) and, in the tree space, ``tree_k.png`` (SR and TL against the filter k);
- with ``--per-house``, ``per_house.json``: each house's SR and the standard error of the split's mean over
  houses (also printed as a table); with ``--failure-modes``, ``failure_modes.json``: where the episodes
  first leave the gold path and, in a synthetic world, room-level failures and the first move's cue (also
  printed); see :mod:`vlndist.eval.analysis`.

``--split test`` on a synthetic world scores the test houses: the R2R-format test annotations carry only
the start, but ``world.json`` keeps the gold paths, restored into a scratch copy of the data directory for
this evaluation only. Real data keeps no test gold: its test split is refused.

When the MLflow run the policy came from is known (a run directory's own SQLite store, or the run behind a
registered / logged model), the pictures and metrics.json are logged as artifacts of that run under
``eval/<OUT name>/`` and the metrics as ``evalcli/<split>/<protocol>/<key>``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from . import analysis
from .policy import PolicyEvaluator
from .report import episode_pictures, format_table, log_to_mlflow, protocol_tag
from .scoring import json_summary, score_results, write_results

FORCED_ERROR_KS = (0, 1, 2, 3)
TREE_KS = (1, 3, 5, "all")


# --- where the policy, its data and its MLflow run are --------------------------------------------------
def resolve_source(checkpoint: str | None = None, model_uri: str | None = None, data: str | None = None,
                   download_dir: str | None = None):
    """Exactly one of ``checkpoint`` (a run directory) / ``model_uri`` (an MLflow model URI), resolved as
    serving resolves it (:func:`vlndist.serve.loading.resolve_policy`). ``data`` overrides the data directory
    the run's ``config.yaml`` names; with a model URI whose artifacts carry no config it is required. A run
    directory whose checkpoints name no MLflow run is matched to its store's run of the same name (training
    names its MLflow run after the directory), else to the source run of its ``model_uri.txt``."""
    from ..serve.loading import registry_info, resolve_policy, source_run_id

    source = resolve_policy(checkpoint, model_uri, data, download_dir)
    if source.run_dir is not None and source.run_id is None and source.tracking_uri:
        try:
            from mlflow import MlflowClient

            client = MlflowClient(tracking_uri=source.tracking_uri)
            exps = [e.experiment_id for e in client.search_experiments()]
            runs = client.search_runs(exps, filter_string=f"attributes.run_name = '{source.run_dir.name}'",
                                      order_by=["attributes.start_time DESC"], max_results=1) if exps else []
            uri_file = source.run_dir / "model_uri.txt"
            if runs:
                source.run_id = runs[0].info.run_id
            elif uri_file.is_file():
                uri = uri_file.read_text().strip()
                source.run_id = registry_info(uri).get("run_id") or source_run_id(uri, source.tracking_uri)
        except Exception as e:  # a store we cannot read: evaluate anyway, say that nothing is logged
            print(f"vlndist: warning: cannot read the MLflow store {source.tracking_uri}: {e}", file=sys.stderr)
    return source


# --- the command --------------------------------------------------------------------------------------------
def _default_out(source, split: str) -> Path:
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
    the pictures, and with ``--per-house`` / ``--failure-modes`` their analyses (see ``vlndist eval --help``)."""
    if args.no_forced_return and not args.forced_errors:
        raise ValueError("--no-forced-return only applies with --forced-errors K (K >= 1)")
    source = resolve_source(args.checkpoint, args.model_uri, args.data)
    if not analysis.needs_test_gold(source.data_dir, args.split):
        return _run_eval(args, source, source.data_dir)
    # the scratch copy must outlive every step that reads the data (scoring, pictures, analyses)
    with tempfile.TemporaryDirectory(prefix="vlndist-eval-") as scratch:
        return _run_eval(args, source, analysis.with_test_gold(source.data_dir, Path(scratch)), gold_from_world=True)


def _run_eval(args, source, data_dir: Path, gold_from_world: bool = False) -> int:
    ev = PolicyEvaluator(source.policy_dir, data_dir, batch=args.batch, seed=args.seed)
    ev.episodes(args.split)  # fail on a bad split before any work
    protocol = {"action_space": args.action_space, "tree_k": args.tree_k, "forced_errors": args.forced_errors,
                "forced_return": False if args.no_forced_return else None}
    ev.env_config(**protocol)  # fail on a bad protocol before any work
    out = Path(args.out).expanduser().resolve() if args.out else _default_out(source, args.split)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    result = ev.run(args.split, args.limit, **protocol)
    env = result.env
    print(f"{source.label}: {ev.meta['model']} on {args.split} ({result.n} instructions"
          f"{', gold paths from world.json' if gold_from_world else ''}), "
          f"{protocol_tag(env)}, max_steps {env['max_steps']}, {result.wall_s:.1f} s")
    print(format_table(result.summary))

    (out / "metrics.json").write_text(json_summary(result.summary) + "\n")
    write_results(out / "results.json", result.trajectories)
    _, records = score_results(ev.data, args.split, result.trajectories, str(out / "results.json"),
                               allow_missing=bool(args.limit))
    analyses = {}
    if args.per_house:
        analyses["per_house"] = analysis.per_house(ev.data, args.split, records)
        print("\n" + analysis.format_per_house(analyses["per_house"]))
    if args.failure_modes:
        analyses["failure_modes"] = analysis.failure_modes(ev.data, args.split, result.trajectories)
        print("\n" + analysis.format_failure_modes(analyses["failure_modes"]))
    if args.sub_splits:
        analyses["sub_splits"] = analysis.sub_splits(ev.data, args.split, records)
        print("\n" + analysis.format_sub_splits(analyses["sub_splits"]))
    for name, value in analyses.items():
        (out / f"{name}.json").write_text(json.dumps(value, indent=1) + "\n")
    pictures = episode_pictures(ev.data, args.split, result.trajectories, records, out, args.pictures)
    from .. import plots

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
            "test_gold_from_world": gold_from_world, "split": args.split, "model": ev.meta["model"], "env": env,
            "limit": args.limit, "seed": args.seed, "n": result.n, "wall_s": round(time.perf_counter() - t0, 2),
            "mlflow_run_id": source.run_id, "pictures": [p.name for p in pictures], "sweeps": sweeps,
            "analyses": list(analyses), "time": time.strftime("%Y-%m-%dT%H:%M:%S")}
    (out / "eval.json").write_text(json.dumps(info, indent=1) + "\n")
    logged = None
    try:
        logged = log_to_mlflow(source, out, result, step=int(ev.meta.get("update", 0) or 0))
    except Exception as e:  # the files are written; a store we cannot write to loses nothing of them
        print(f"vlndist: warning: not logged to MLflow ({type(e).__name__}: {e})", file=sys.stderr)
    files = ["metrics.json", "results.json", "eval.json"] + [f"{name}.json" for name in analyses]
    print(f"wrote {out}/ ({', '.join(files)}, {len(pictures)} pictures)"
          + (f"; logged to MLflow run {logged}" if logged else "; no MLflow run known: nothing logged"))
    return 0


def run_sweeps(ev: PolicyEvaluator, split: str, protocol: dict, out: Path, limit: int = 0,
               forced_ks=FORCED_ERROR_KS, tree_ks=TREE_KS, title: str = "") -> dict:
    """SR under k forced errors (k in ``forced_ks``) and, in the tree space, SR and TL for each filter k;
    writes forced_errors.png / tree_k.png; returns {name: {"k": [...], "sr": [...], "tl": [...]}}."""
    from .. import plots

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
    e.add_argument("--split", required=True,
                   help="a split with gold paths; test on a synthetic world (gold restored from world.json)")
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
    e.add_argument("--per-house", action="store_true",
                   help="also each house's SR and the standard error of the split's mean over houses: per_house.json")
    e.add_argument("--failure-modes", action="store_true",
                   help="also where the episodes first leave the gold path (with room-level failures in a "
                        "synthetic world): failure_modes.json")
    e.add_argument("--sub-splits", action="store_true",
                   help="also TL, SR and the repeated-error rate on the repeated-entity, long-trajectory (> 6 "
                        "steps) and long-instruction (longest 20%%) sub-datasets: sub_splits.json")
    e.add_argument("--seed", type=int, default=0, help="seed of the forced-error choices")
    e.add_argument("--batch", type=int, default=64, help="envs stepped together (default: %(default)s)")
    e.add_argument("--out", help="output directory (default: RUN/eval/<split>-<time>)")
    e.set_defaults(func=run_eval)
