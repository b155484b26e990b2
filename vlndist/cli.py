"""The ``vlndist`` command line. Every subcommand has ``--help``; bad input exits non-zero with a message
that names the file, the record or the value that was wrong."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

DEFAULT_WORLD = Path("data") / "synthetic"


def _data_check(args) -> int:
    from .data.check import check_data_dir

    report = check_data_dir(args.data, args.split or None)
    print(report.format())
    return 0 if report.ok else 1


def _data_synth(args) -> int:
    from .data.synth import SynthConfig, generate_world

    config = SynthConfig() if args.scans is None else SynthConfig.with_scans(args.scans)
    t = time.perf_counter()
    stats = generate_world(Path(args.out), config, seed=args.seed, overwrite=args.overwrite)
    print(f"wrote {args.out} in {time.perf_counter() - t:.2f} s")
    _print_stats(stats)
    return 0


def _data_stats(args) -> int:
    from .data.synth.stats import world_statistics

    _print_stats(world_statistics(Path(args.data)))
    return 0


def _print_stats(stats: dict) -> None:
    width = max((len(k) for k in stats), default=0)
    for k, v in stats.items():
        if isinstance(v, float):
            v = f"{v:.2f}"
        elif isinstance(v, dict):
            v = ", ".join(f"{a}: {b:.2f}" if isinstance(b, float) else f"{a}: {b}" for a, b in v.items())
        print(f"  {k:<{width}}  {v}")


def _eval_file(args) -> int:
    from .data import DataDir
    from .eval.report import format_table
    from .eval.scoring import json_summary, parse_results, score_results

    data = DataDir(args.data)
    path = Path(args.results)
    if not path.is_file():
        raise FileNotFoundError(f"results file not found: {path}")
    results = parse_results(path.read_bytes(), str(path))
    summary, _ = score_results(data, args.split, results, str(path), allow_missing=args.allow_missing)
    print(format_table(summary))
    if args.json:
        print(json_summary(summary))
    return 0


def _baseline(args) -> int:
    from . import metrics
    from .baselines import make_agent, run_agent
    from .data import DataDir
    from .eval.report import format_table
    from .eval.scoring import episode_record, json_summary, write_results

    data = DataDir(args.data)
    walks = run_agent(data, args.split, make_agent(args.agent, data), seed=args.seed, limit=args.limit)
    episodes = {e.instr_id: e for e in data.episodes(args.split)}
    summary = metrics.pool([episode_record(data, episodes[i], w) for i, w in walks.items()])
    print(f"{args.agent} agent on {args.split}:")
    print(format_table(summary))
    if args.results:
        write_results(Path(args.results), {i: [data.scan(episodes[i].scan).viewpoint_ids[v] for v in w]
                                           for i, w in walks.items()})
    if args.json:
        print(json_summary(summary))
    return 0


def _quickstart(args) -> int:
    """The main job at this stage: the synthetic world, its statistics, and the floors and ceiling."""
    from . import metrics
    from .baselines import make_agent, run_agent
    from .data import DataDir
    from .data.synth import SynthConfig, generate_world
    from .data.synth.stats import world_statistics
    from .eval.report import format_rows
    from .eval.scoring import episode_record

    out = Path(args.out)
    t = time.perf_counter()
    generate_world(out, SynthConfig(), seed=args.seed, overwrite=True)
    print(f"== synthetic world (seed {args.seed}) written to {out} in {time.perf_counter() - t:.2f} s")
    _print_stats(world_statistics(out))
    data = DataDir(out)
    episodes = {e.instr_id: e for e in data.episodes(args.split)}
    rows = []
    for name in ("shortest", "random", "rules"):
        walks = run_agent(data, args.split, make_agent(name, data), seed=args.seed)
        rows.append((name, metrics.pool([episode_record(data, episodes[i], w) for i, w in walks.items()])))
    print(f"\n== baseline agents on {args.split} ({len(episodes)} instructions)")
    print(format_rows(rows))
    return 0


def _configs(args) -> int:
    """List the packaged experiment configs (``vlndist train --config NAME``) with their one-line descriptions."""
    from learner.config import config_description, config_dir, packaged_configs

    configs = packaged_configs()
    width = max(len(name) for name in configs)
    print(f"packaged configs ({config_dir()}); train one with vlndist train --config NAME (a path works too):")
    for name, path in configs.items():
        print(f"  {name:<{width}}  {config_description(path)}")
    return 0


def _load_train_config(args, path):
    """The config of ``vlndist train``: ``path`` (a file or a packaged name) with ``--set`` overrides and
    ``--data`` (which replaces the config key ``data``)."""
    import dataclasses

    from learner.config import load_config

    config = load_config(path, args.set or [])
    if args.data:
        config = dataclasses.replace(config, data=str(Path(args.data).expanduser().resolve()))
    return config


def _train(args) -> int:
    """Train a policy as a config says: in one process, or on a Ray cluster with --address (auto, ray://HOST:PORT);
    prints the evaluation table at the end. --config takes a file or the name of a packaged config (vlndist
    configs lists them)."""

    if args.address:
        from learner.distributed import train_distributed

        def run(config, out, resume=False):
            return train_distributed(config, out, tracking_uri=args.tracking_uri, address=args.address, resume=resume)
    else:
        from learner.local import train

        def run(config, out, resume=False):
            return train(config, out, tracking_uri=args.tracking_uri, resume=resume)
    if args.resume:
        run_dir = Path(args.resume)
        run(_load_train_config(args, args.config or run_dir / "config.yaml"), run_dir, resume=True)
        return 0
    if not args.config:
        raise ValueError("train needs --config NAME|FILE (or --resume RUN); vlndist configs lists the packaged ones")
    run(_load_train_config(args, args.config), Path(args.out) if args.out else None)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vlndist", description=__import__("vlndist").__doc__)
    p.add_argument("--version", action="version", version=f"vlndist {__import__('vlndist').__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    q = sub.add_parser("quickstart", help="generate the synthetic world and print its statistics and baselines",
                       description=_quickstart.__doc__)
    q.add_argument("--out", default=str(DEFAULT_WORLD), help="where to write the world (default: %(default)s)")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--split", default="val_unseen")
    q.set_defaults(func=_quickstart)

    t = sub.add_parser("train", help="train a policy (a packaged config or a YAML file), in one process or on Ray",
                       description=_train.__doc__)
    t.add_argument("--config", metavar="NAME|FILE",
                   help="a packaged config by name (e.g. smoke, quickstart: vlndist configs lists them) or a YAML file")
    t.add_argument("--data", metavar="DIR", help="the data directory (replaces the config's data: e.g. the real R2R "
                                                 "data for data: r2r, which otherwise comes from VLNDIST_R2R_DIR)")
    t.add_argument("--resume", metavar="RUN", help="continue a run directory from its newest good checkpoint")
    t.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config value (repeatable)")
    t.add_argument("--out", help="run directory (default: $VLNDIST_RUNS/<name>-<time>, VLNDIST_RUNS=./runs)")
    t.add_argument("--tracking-uri", help="an MLflow tracking URI (default: SQLite in the run directory)")
    t.add_argument("--address", help="train on Ray: auto (the running cluster), local (a new Ray on this machine) "
                                     "or ray://HOST:PORT (default: one process, no Ray)")
    t.set_defaults(func=_train)
    c = sub.add_parser("configs", help="list the packaged experiment configs with their descriptions",
                       description=_configs.__doc__)
    c.set_defaults(func=_configs)

    from .eval.command import add_eval_parser
    from .eval.predict import add_predict_parser
    from .serve.cli import add_serve_parser

    add_eval_parser(sub)
    add_predict_parser(sub)
    add_serve_parser(sub)
    d = sub.add_parser("data", help="validate, generate and describe R2R-format data directories")
    dsub = d.add_subparsers(dest="data_command", metavar="ACTION", required=True)
    c = dsub.add_parser("check", help="validate a data directory and print its counts")
    c.add_argument("--data", required=True, help="an R2R-format data directory")
    c.add_argument("--split", action="append", help="check only these splits (repeatable)")
    c.set_defaults(func=_data_check)
    s = dsub.add_parser("synth", help="write the synthetic world in the R2R layout")
    s.add_argument("--out", required=True, help="output directory (new, or a previous synthetic world)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--scans", type=int, default=None, help="number of houses in all (default: the generator's)")
    s.add_argument("--overwrite", action="store_true", help="replace a previous synthetic world in --out")
    s.set_defaults(func=_data_synth)
    st = dsub.add_parser("stats", help="print the statistics of a data directory (synthetic or real)")
    st.add_argument("--data", required=True)
    st.set_defaults(func=_data_stats)

    e = sub.add_parser("eval-file", help="score a results file in the standard R2R format")
    e.add_argument("--data", required=True)
    e.add_argument("--split", required=True)
    e.add_argument("--results", required=True, help='[{"instr_id": ..., "trajectory": [[vp, heading, elev], ...]}]')
    e.add_argument("--json", action="store_true", help="print one JSON object of the metrics as the last line")
    e.add_argument("--allow-missing", action="store_true", help="score a subset of the split's instructions")
    e.set_defaults(func=_eval_file)

    b = sub.add_parser("baseline", help="run a reference agent (shortest, random, rules) on a split")
    b.add_argument("--data", required=True)
    b.add_argument("--split", required=True)
    b.add_argument("--agent", choices=("shortest", "random", "rules"), required=True)
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--limit", type=int, default=None, help="only the first N instructions")
    b.add_argument("--results", help="also write the trajectories in the standard results format")
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=_baseline)
    return p


def main(argv: list[str] | None = None) -> int:
    from .data import DataError, WriteError

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (DataError, WriteError, FileNotFoundError, KeyError, ValueError) as e:
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"vlndist: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
