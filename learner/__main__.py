"""``python -m learner``: the entry point of a Ray job (``ray job submit --working-dir . -- python -m learner
--config configs/smoke.yaml --out /abs/runs/smoke``), also usable by hand against a running cluster.

In a job the working directory is a temporary copy that Ray deletes afterwards, so everything that must
outlive the job resolves to an absolute path: the run directory (``--out`` or ``$VLNDIST_RUNS``), the data
(``data:`` in the config, ``$VLNDIST_R2R_DIR``, or the synthetic world under ``$VLNDIST_CACHE``) and the
tracking URI (``--tracking-uri`` / ``$MLFLOW_TRACKING_URI``; the default is SQLite in the run directory).
A relative one is refused with a message naming what to set.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path


def job_paths_problem(out: str | None, config, tracking_uri: str | None, in_job: bool) -> str | None:
    """Why the paths of this run would land in the job's temporary working directory; None when fine."""
    if not in_job:
        return None
    if out:
        if not Path(out).expanduser().is_absolute():
            return (f"--out {out!r} is relative: in a Ray job it would point into the job's temporary working "
                    "directory copy, deleted afterwards; pass an absolute --out (or set VLNDIST_RUNS to an "
                    "absolute directory in the runtime env)")
    else:
        runs = os.environ.get("VLNDIST_RUNS")
        if not runs or not Path(runs).expanduser().is_absolute():
            got = f"VLNDIST_RUNS={runs!r} is relative" if runs else "neither --out nor VLNDIST_RUNS is set"
            return (f"{got}: in a Ray job the run directory must be absolute; pass --out ABS_DIR or set "
                    "VLNDIST_RUNS to an absolute directory (runtime_env env_vars)")
    if config.data == "r2r":  # the directory of VLNDIST_R2R_DIR, as the job's runtime env sets it
        r2r = os.environ.get("VLNDIST_R2R_DIR")
        if r2r and not Path(r2r).expanduser().is_absolute():
            return (f"VLNDIST_R2R_DIR={r2r!r} is relative: in a Ray job it would point into the job's temporary "
                    "working directory; set it to an absolute directory in the runtime env")
    elif config.data != "synthetic" and not Path(config.data).expanduser().is_absolute():
        return (f"config data={config.data!r} is relative to the job's temporary working directory: give an "
                "absolute path, e.g. data: ${VLNDIST_R2R_DIR} with VLNDIST_R2R_DIR set in the runtime env")
    cache = os.environ.get("VLNDIST_CACHE")
    if cache and not Path(cache).expanduser().is_absolute():
        return f"VLNDIST_CACHE={cache!r} is relative: set it to an absolute directory in the runtime env"
    uri = tracking_uri or os.environ.get("MLFLOW_TRACKING_URI")
    if uri:
        path = None  # the local path a file-based store writes to; None for a tracking server (http://...)
        if uri.startswith("sqlite:///"):
            path = uri[len("sqlite:///"):]
        elif uri.startswith("file:"):
            path = uri[len("file://"):] if uri.startswith("file://") else uri[len("file:"):]
        elif "://" not in uri:
            path = uri
        if path is not None and not path.startswith("/"):
            return (f"tracking URI {uri!r} is relative: use an absolute path (sqlite:////abs/mlflow.db) or a "
                    "tracking server (http://HOST:5000) in --tracking-uri / MLFLOW_TRACKING_URI")
    return None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m learner", description=__doc__.split("\n\n")[0])
    p.add_argument("--config", required=False, help="experiment config: a packaged name (smoke) or a YAML file")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key (dotted for sections: env.reward=distance); repeatable")
    p.add_argument("--out", help="run directory (absolute in a Ray job); default $VLNDIST_RUNS/<name>-<time>")
    p.add_argument("--address", default=None,
                   help="Ray cluster: auto (the running one), ray://HOST:10001; default: the job's cluster, "
                        "else a new local Ray")
    p.add_argument("--tracking-uri", default=None, help="MLflow tracking URI (default SQLite in the run directory)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its newest checkpoint")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)

    from learner.config import load_config
    from vlndist.data.errors import WriteError

    from .distributed import in_ray_job, train_distributed

    try:
        if args.resume and not args.out:
            raise ValueError("--resume needs --out RUN_DIR (the run to continue)")
        if args.config:
            config = load_config(args.config, args.overrides)
        elif args.resume:
            config = load_config(Path(args.out) / "config.yaml", args.overrides)
        else:
            raise ValueError("python -m learner needs --config FILE (or --resume --out RUN_DIR)")
        problem = job_paths_problem(args.out, config, args.tracking_uri, in_ray_job())
        if problem:
            raise ValueError(problem)
        if args.out is None and in_ray_job():
            args.out = str(Path(os.environ["VLNDIST_RUNS"]) / f"{config.name}-{time.strftime('%Y%m%d-%H%M%S')}")
        train_distributed(config, Path(args.out).expanduser() if args.out else None, tracking_uri=args.tracking_uri,
                          address=args.address, resume=args.resume, quiet=args.quiet)
    except (ValueError, FileNotFoundError, WriteError) as e:
        print(f"python -m learner: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
