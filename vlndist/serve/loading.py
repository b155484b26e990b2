"""Where a served model comes from: a run directory (``--checkpoint RUN``) or an MLflow model URI
(``--model-uri models:/NAME@ALIAS``), resolved by :func:`resolve_policy` to a directory written by
``Policy.save`` (safetensors + JSON, so loading executes no pickled code), a data directory and, when known,
the MLflow run and tracking store it belongs to. :func:`load_engine` is that plus :meth:`Engine.load`.

Assumption for MLflow URIs: the model's artifacts, downloaded with ``mlflow.artifacts.download_artifacts``,
are a directory holding ``policy/`` (``policy.json`` + ``weights.safetensors``, as ``Policy.save`` writes),
or are that policy directory themselves; an optional ``config.yaml`` beside it names the data directory
(``data:``), as in a run directory. ``--data`` overrides it."""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import yaml

from .engine import Engine


@dataclass
class PolicySource:
    """A resolved ``--checkpoint`` / ``--model-uri``."""

    label: str  # the run directory or the model URI, as given
    policy_dir: Path  # the directory Policy.save wrote (policy.json + weights.safetensors)
    data_dir: Path  # has connectivity/
    run_dir: Path | None  # the run directory (``--checkpoint`` only)
    run_id: str | None  # the MLflow run the policy belongs to, when known
    tracking_uri: str | None  # where that run is: the run directory's own store, else the default one
    info: dict  # what the engine reports: source, run_id and (for a registered model) version


def policy_dir_of(root: Path, what: str) -> Path:
    """The saved policy in ``root`` (a run dir, an MLflow pyfunc's artifacts, or a policy dir itself);
    FileNotFoundError naming ``what`` when there is none."""
    for cand in (root / "policy", root / "artifacts" / "policy", root):
        if (cand / "policy.json").is_file() and (cand / "weights.safetensors").is_file():
            return cand
    raise FileNotFoundError(f"{what}: no saved policy (expected {root}/policy/policy.json and weights.safetensors, "
                            "as written by vlndist train)")


def config_data(root: Path) -> Path | None:
    """The data directory named by the run config beside ``root`` (None when none names a real one)."""
    for cfg in (root / "config.yaml", root.parent / "config.yaml", root / "artifacts" / "config.yaml"):
        if cfg.is_file():
            try:
                data = (yaml.safe_load(cfg.read_text()) or {}).get("data")
            except (OSError, yaml.YAMLError, AttributeError) as e:
                raise ValueError(f"{cfg}: cannot read the run config: {e}") from None
            if data and data != "synthetic":
                return Path(data)
    return None


def run_id_of(run_dir: Path) -> str | None:
    """The MLflow run of a run directory, from its newest checkpoint (None when there is none)."""
    ckpts = sorted(run_dir.glob("checkpoints/step-*/state.json"), key=lambda p: int(p.parent.name.split("-")[1]))
    if ckpts:
        try:
            return json.loads(ckpts[-1].read_text()).get("mlflow_run_id")
        except (OSError, ValueError):
            return None
    return None


def run_tracking_uri(run_dir: Path) -> str | None:
    """The tracking URI of a run directory: its own SQLite store ``RUN/mlflow/mlflow.db`` when there is
    one, its artifact locations pointed at where the directory is now (a copied or moved run logs into
    itself: :func:`vlndist.runstore.open_store`), else ``$MLFLOW_TRACKING_URI``."""
    from .. import runstore

    if runstore.store_db(run_dir).is_file():
        return runstore.open_store(run_dir)
    return os.environ.get("MLFLOW_TRACKING_URI")


def registry_info(uri: str) -> dict:
    """Version and run of ``models:/NAME@ALIAS`` or ``models:/NAME/VERSION`` (empty if not a registry URI)."""
    m = re.fullmatch(r"models:/([^/@]+)(?:@([^/]+)|/(\d+))", uri)
    if not m:
        return {}
    try:
        from mlflow import MlflowClient

        client = MlflowClient()
        mv = client.get_model_version_by_alias(m[1], m[2]) if m[2] else client.get_model_version(m[1], m[3])
        return {"version": f"{m[1]}/{mv.version}", "run_id": mv.run_id}
    except Exception:  # the registry may be unreachable; the model still serves
        return {}


def source_run_id(uri: str, tracking_uri: str | None = None) -> str | None:
    """The run behind a URI that is not a registry version: a logged model ``models:/m-<id>`` (its source
    run) or ``runs:/ID/...``; None when it cannot be told. Registry URIs: :func:`registry_info`."""
    if uri.startswith("models:/m-"):
        try:
            from mlflow import MlflowClient

            return MlflowClient(tracking_uri=tracking_uri).get_logged_model(uri.split("/", 1)[1]).source_run_id
        except Exception:  # an unreachable store only loses the link to the run
            return None
    if uri.startswith("runs:/"):
        return uri.split("/")[1] or None
    return None


def download_model(model_uri: str, download_dir: str | None = None) -> Path:
    """The artifacts of an MLflow model URI in a local directory (a new temporary one by default); a
    ValueError naming the URI when they cannot be fetched."""
    import mlflow

    dst = download_dir or tempfile.mkdtemp(prefix="vlndist-model-")
    try:
        return Path(mlflow.artifacts.download_artifacts(artifact_uri=model_uri, dst_path=dst)).resolve()
    except Exception as e:
        if not download_dir:
            shutil.rmtree(dst, ignore_errors=True)
        raise ValueError(f"--model-uri {model_uri}: cannot download the model: {e}") from None


def resolve_policy(checkpoint: str | None = None, model_uri: str | None = None, data: str | None = None,
                   download_dir: str | None = None) -> PolicySource:
    """Exactly one of ``checkpoint`` (a run directory) / ``model_uri`` (downloaded into ``download_dir``);
    ``data`` overrides the data directory the run's ``config.yaml`` names."""
    if (checkpoint is None) == (model_uri is None):
        raise ValueError("give exactly one of --checkpoint RUN or --model-uri models:/NAME@ALIAS")
    label = checkpoint or model_uri
    if checkpoint is not None:
        root = Path(checkpoint).expanduser().resolve()
        if not root.is_dir():
            raise FileNotFoundError(f"--checkpoint {checkpoint}: no such run directory")
        run_dir, tracking, run_id = root, run_tracking_uri(root), run_id_of(root)
        info = {"source": str(root), "run_id": run_id}
    else:
        import mlflow

        root = download_model(model_uri, download_dir)
        run_dir, tracking, registry = None, mlflow.get_tracking_uri(), registry_info(model_uri)
        run_id = registry.get("run_id") or source_run_id(model_uri, tracking)
        info = {"source": model_uri, **registry}
    policy_dir = policy_dir_of(root, label)
    data_dir = Path(data).expanduser() if data else config_data(policy_dir.parent if policy_dir != root else root)
    if data_dir is None:
        raise ValueError(f"{label}: no data directory in its config.yaml; pass --data DIR")
    if not (data_dir / "connectivity").is_dir():
        raise FileNotFoundError(f"data directory {data_dir}: no connectivity/ folder")
    return PolicySource(label, policy_dir, data_dir, run_dir, run_id, tracking, info)


def load_engine(checkpoint: str | None = None, model_uri: str | None = None, data: str | None = None,
                download_dir: str | None = None) -> Engine:
    """An engine for exactly one of ``checkpoint`` / ``model_uri``; ``data`` overrides the run's data dir.

    A model URI is downloaded into ``download_dir`` or, by default, a temporary directory that is removed
    once the engine is loaded, whether or not loading succeeds: the engine holds the policy in memory and
    reads nothing more from the artifacts (the data directory is elsewhere: ``--data`` or the config's)."""
    tmp = None
    if model_uri is not None and download_dir is None:
        tmp = download_dir = tempfile.mkdtemp(prefix="vlndist-model-")
    try:
        src = resolve_policy(checkpoint, model_uri, data, download_dir)
        if tmp is not None and Path(tmp).resolve() in src.data_dir.resolve().parents:
            raise ValueError(f"{model_uri}: the data directory is inside the downloaded artifacts; pass --data DIR")
        return Engine.load(src.policy_dir, src.data_dir, src.info)
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
