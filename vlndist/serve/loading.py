"""Where a served model comes from: a run directory (``--checkpoint RUN``) or an MLflow registered model
(``--model-uri models:/NAME@ALIAS``), resolved to a directory written by ``Policy.save`` (safetensors +
JSON, so loading executes no pickled code) and a data directory.

Assumption for MLflow URIs: the model's artifacts, downloaded with ``mlflow.artifacts.download_artifacts``,
are a directory holding ``policy/`` (``policy.json`` + ``weights.safetensors``, as ``Policy.save`` writes),
or are that policy directory themselves; an optional ``config.yaml`` beside it names the data directory
(``data:``), as in a run directory. ``--data`` overrides it."""

from __future__ import annotations

import json
import re
import tempfile
from pathlib import Path

import yaml

from .engine import Engine


def _policy_dir(root: Path, what: str) -> Path:
    for cand in (root / "policy", root / "artifacts" / "policy", root):  # a run dir, an MLflow pyfunc, a policy
        if (cand / "policy.json").is_file() and (cand / "weights.safetensors").is_file():
            return cand
    raise FileNotFoundError(f"{what}: no saved policy (expected {root}/policy/policy.json and weights.safetensors, "
                            "as written by vlndist train)")


def _config_data(root: Path) -> Path | None:
    for cfg in (root / "config.yaml", root.parent / "config.yaml", root / "artifacts" / "config.yaml"):
        if cfg.is_file():
            try:
                data = (yaml.safe_load(cfg.read_text()) or {}).get("data")
            except (OSError, yaml.YAMLError, AttributeError) as e:
                raise ValueError(f"{cfg}: cannot read the run config: {e}") from None
            if data and data != "synthetic":
                return Path(data)
    return None


def _run_id(root: Path) -> str | None:
    """The MLflow run of a run directory, from its newest checkpoint (None when there is none)."""
    ckpts = sorted(root.glob("checkpoints/step-*/state.json"), key=lambda p: int(p.parent.name.split("-")[1]))
    if ckpts:
        try:
            return json.loads(ckpts[-1].read_text()).get("mlflow_run_id")
        except (OSError, ValueError):
            return None
    return None


def _registry_info(uri: str) -> dict:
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


def download_model(model_uri: str, download_dir: str | None = None) -> Path:
    """The artifacts of an MLflow model URI in a local directory (a new temporary one by default); a
    ValueError naming the URI when they cannot be fetched."""
    import mlflow

    dst = download_dir or tempfile.mkdtemp(prefix="vlndist-model-")
    try:
        return Path(mlflow.artifacts.download_artifacts(artifact_uri=model_uri, dst_path=dst)).resolve()
    except Exception as e:
        raise ValueError(f"--model-uri {model_uri}: cannot download the model: {e}") from None


def load_engine(checkpoint: str | None = None, model_uri: str | None = None, data: str | None = None,
                download_dir: str | None = None) -> Engine:
    """An engine for exactly one of ``checkpoint`` / ``model_uri``; ``data`` overrides the run's data dir."""
    if (checkpoint is None) == (model_uri is None):
        raise ValueError("give exactly one of --checkpoint RUN or --model-uri models:/NAME@ALIAS")
    if checkpoint is not None:
        root = Path(checkpoint).expanduser().resolve()
        if not root.is_dir():
            raise FileNotFoundError(f"--checkpoint {checkpoint}: no such directory")
        info = {"source": str(root), "run_id": _run_id(root)}
    else:
        root = download_model(model_uri, download_dir)
        info = {"source": model_uri, **_registry_info(model_uri)}
    policy_dir = _policy_dir(root, checkpoint or model_uri)
    data_dir = Path(data).expanduser() if data else _config_data(policy_dir.parent if policy_dir != root else root)
    if data_dir is None:
        raise ValueError(f"{checkpoint or model_uri}: no data directory in its config.yaml; pass --data DIR")
    if not (data_dir / "connectivity").is_dir():
        raise FileNotFoundError(f"data directory {data_dir}: no connectivity/ folder")
    return Engine.load(policy_dir, data_dir, info)
