"""The MLflow run of a training: parameters, metrics, artifacts and the selected policy as an MLflow model."""

from __future__ import annotations

import logging
import os
import warnings
from importlib import metadata
from pathlib import Path

import numpy as np

from vlndist import runstore

from .config import TrainConfig


def finite(values: dict) -> dict:
    """The finite numbers of ``values`` as floats (MLflow refuses None, NaN and inf)."""
    return {k: float(v) for k, v in values.items() if v is not None and np.isfinite(v)}


class Tracker:
    """MLflow run of a training (the run directory's own SQLite store, :mod:`vlndist.runstore`, unless a URI
    is given)."""

    def __init__(self, run_dir: Path, config: TrainConfig, uri: str | None, run_id: str | None = None):
        import mlflow

        self.mlflow = mlflow
        # MLflow's own INFO lines (creating the store's tables, ...) are not the training's output
        logging.getLogger("mlflow").setLevel(logging.WARNING)
        # nor its progress bar when logging the model reads artifacts back (the user may turn it on)
        os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
        # mlflow.set_tracking_uri also sets MLFLOW_TRACKING_URI; end() puts it back, so a second training
        # in the same process does not log into this run's store
        self._env_uri = os.environ.get("MLFLOW_TRACKING_URI")
        uri = uri or os.environ.get("MLFLOW_TRACKING_URI")
        (run_dir / runstore.STORE_DIR).mkdir(parents=True, exist_ok=True)
        runstore.forget_cached_locations()  # a resumed run's id may be cached with the folder of a copy
        if not uri:  # the run directory's own store, pointed at where the directory is now (a moved run resumes)
            runstore.relocate(run_dir)
            uri = runstore.store_uri(run_dir)
        mlflow.set_tracking_uri(uri)
        exp = mlflow.get_experiment_by_name(config.name)
        exp_id = exp.experiment_id if exp else mlflow.create_experiment(
            config.name, artifact_location=runstore.artifact_root(run_dir))
        if run_id is not None:  # a resumed training continues its MLflow run
            self.run = mlflow.start_run(run_id=run_id)
            return
        self.run = mlflow.start_run(experiment_id=exp_id, run_name=run_dir.name)
        flat = {}

        def walk(prefix, value):
            if isinstance(value, dict):
                for k, v in value.items():
                    walk(f"{prefix}{k}.", v)
            else:
                flat[prefix[:-1]] = str(value)[:500]
        walk("", config.to_dict())
        mlflow.log_params(flat)

    def log(self, values: dict, step: int) -> None:
        clean = finite(values)
        if clean:
            self.mlflow.log_metrics(clean, step=step)

    def artifact(self, path: Path, sub: str | None = None) -> None:
        self.mlflow.log_artifact(str(path), sub)

    def log_policy(self, run_dir: Path, register: str = "", alias: str = "", metrics: dict | None = None) -> str:
        """The selected policy (``RUN/policy``) as an MLflow models-from-code pyfunc (weights: the safetensors
        artifact, so loading runs no pickled code; the signature: the rows' schema,
        :data:`vlndist.serve.mlflow_model.SIGNATURE`), requiring the vlndist release that trained it, with
        ``metrics`` (the selected policy's evaluation) attached to the logged model; registered as
        ``register`` with ``alias`` when asked. Returns the model URI."""
        from vlndist.serve import mlflow_model

        try:
            requirement = f"vlndist=={metadata.version('vlndist')}"
        except metadata.PackageNotFoundError:  # run from a source tree that was never installed
            requirement = "vlndist"
        with warnings.catch_warnings():
            # no input example: MLflow would validate one by loading the model, which needs the data directory
            warnings.filterwarnings("ignore", message=r".*An input example was not provided", category=UserWarning)
            info = self.mlflow.pyfunc.log_model(
                name="policy", python_model=mlflow_model.__file__, signature=mlflow_model.SIGNATURE,
                artifacts={"policy": str(run_dir / "policy"), "config": str(run_dir / "config.yaml")},
                pip_requirements=[requirement], registered_model_name=register or None)
        clean = finite(metrics or {})
        if clean:
            self.mlflow.log_metrics(clean, model_id=info.model_id)
        if register:
            version = info.registered_model_version
            if alias:
                self.mlflow.MlflowClient().set_registered_model_alias(register, alias, version)
            return f"models:/{register}@{alias}" if alias else f"models:/{register}/{version}"
        return info.model_uri

    def end(self, status: str = "FINISHED") -> None:
        self.mlflow.end_run(status=status)
        if self._env_uri is None:
            os.environ.pop("MLFLOW_TRACKING_URI", None)
        else:
            os.environ["MLFLOW_TRACKING_URI"] = self._env_uri
