"""deploy/: every manifest and config parses and has the fields Ray and KubeRay require; the job entry
points they name exist and their config overrides are valid; the scripts are well-formed."""

from __future__ import annotations

import os
import shlex
import subprocess
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
KUBERAY = DEPLOY / "kuberay"


def load(path: Path):
    try:
        return yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        pytest.fail(f"{path.relative_to(ROOT)} is not valid YAML: {e}")


def test_every_yaml_in_deploy_parses_to_a_mapping():
    files = sorted(DEPLOY.rglob("*.yaml")) + sorted(DEPLOY.rglob("*.yml"))
    names = {str(p.relative_to(DEPLOY)) for p in files}
    assert {"runtime_env.yaml", "kuberay/rayjob.yaml", "kuberay/rayservice.yaml"} <= names
    for p in files:
        assert isinstance(load(p), dict), p


def check_runtime_env(env: dict, where: str) -> None:
    from ray.runtime_env import RuntimeEnv

    unknown = set(env) - set(RuntimeEnv.known_fields)
    assert not unknown, f"{where}: unknown runtime_env keys {sorted(unknown)}"
    RuntimeEnv(**env)  # Ray's own validation (pip file, env_vars types, ...)
    for k, v in (env.get("env_vars") or {}).items():
        assert isinstance(k, str) and isinstance(v, str), f"{where}: env_vars.{k} must be a string, got {v!r}"
    for k in ("VLNDIST_RUNS", "VLNDIST_CACHE", "VLNDIST_R2R_DIR"):
        if k in (env.get("env_vars") or {}):
            assert env["env_vars"][k].startswith("/"), f"{where}: {k} must be absolute in a job"


def test_runtime_env_is_valid_and_keeps_the_upload_small(monkeypatch):
    monkeypatch.chdir(ROOT)  # its paths (working_dir, the pip file) are relative to the repository root
    env = load(DEPLOY / "runtime_env.yaml")
    check_runtime_env(env, "deploy/runtime_env.yaml")
    assert env["working_dir"] == "."
    assert {".venv/", "runs/", "data/"} <= set(env["excludes"])
    assert (ROOT / env["pip"]).is_file()


def test_requirements_parse_and_cover_the_imports():
    from packaging.requirements import Requirement

    reqs = [Requirement(line) for line in (DEPLOY / "requirements.txt").read_text().splitlines()
            if line.strip() and not line.startswith("#")]
    names = {r.name.lower() for r in reqs}
    assert {"torch", "mlflow", "msgpack", "safetensors", "h5py", "networkx", "gymnasium", "scipy"} <= names
    assert "ray" not in names  # the cluster image pins Ray; a job must not install another one


def _cluster_groups(spec: dict, where: str) -> None:
    import ray

    assert spec.get("rayVersion") == ray.__version__, f"{where}: rayVersion {spec.get('rayVersion')} != {ray.__version__}"
    head = spec["headGroupSpec"]
    assert isinstance(head["rayStartParams"], dict)
    for k, v in head["rayStartParams"].items():
        assert isinstance(v, str), f"{where}: headGroupSpec.rayStartParams.{k} must be a string (KubeRay), got {v!r}"
    containers = head["template"]["spec"]["containers"]
    assert containers and all(c.get("image") and c.get("name") for c in containers)
    ports = {p["containerPort"] for p in containers[0].get("ports", [])}
    assert {6379, 8265} <= ports, f"{where}: the head must expose the GCS (6379) and the dashboard/job API (8265)"
    groups = spec["workerGroupSpecs"]
    assert isinstance(groups, list) and groups
    for g in groups:
        assert g.get("groupName")
        assert g.get("minReplicas", 0) <= g["replicas"] <= g.get("maxReplicas", g["replicas"]), g["groupName"]
        assert isinstance(g.get("rayStartParams", {}), dict)
        assert all(c.get("image") for c in g["template"]["spec"]["containers"])
        _check_volumes(g["template"]["spec"], f"{where}: {g['groupName']}")
    _check_volumes(head["template"]["spec"], f"{where}: head")


def _check_volumes(pod: dict, where: str) -> None:
    volumes = {v["name"] for v in pod.get("volumes", [])}
    for c in pod["containers"]:
        for m in c.get("volumeMounts", []):
            assert m["name"] in volumes, f"{where}: volumeMount {m['name']!r} has no volume"


def test_rayjob_manifest(monkeypatch):
    from learner.config import load_config

    doc = load(KUBERAY / "rayjob.yaml")
    assert doc["apiVersion"] == "ray.io/v1" and doc["kind"] == "RayJob" and doc["metadata"]["name"]
    spec = doc["spec"]
    argv = shlex.split(spec["entrypoint"])
    assert argv[:3] == ["python", "-m", "learner"], argv
    config = argv[argv.index("--config") + 1]
    out = argv[argv.index("--out") + 1]
    assert out.startswith("/"), "the RayJob's --out must be absolute (a job's working dir is temporary)"
    sets = [argv[i + 1] for i, a in enumerate(argv) if a == "--set"]
    train = load_config(ROOT / config, sets)  # the config exists and every override is a valid key and value
    from learner.distributed import fit_cpus

    fit_cpus(train, _cluster_cpus(spec["rayClusterSpec"]))  # its actors fit the cluster the RayJob brings up
    env = yaml.safe_load(spec["runtimeEnvYAML"])
    monkeypatch.chdir(ROOT)
    check_runtime_env(env, "RayJob runtimeEnvYAML")
    assert spec.get("submissionMode", "K8sJobMode") in ("K8sJobMode", "HTTPMode", "InteractiveMode", "SidecarMode")
    _cluster_groups(spec["rayClusterSpec"], "RayJob rayClusterSpec")
    mount = {m["mountPath"] for c in spec["rayClusterSpec"]["headGroupSpec"]["template"]["spec"]["containers"]
             for m in c.get("volumeMounts", [])}
    assert any(out.startswith(m) for m in mount), f"--out {out} is not on a volume the head mounts ({mount})"


def _cluster_cpus(cluster: dict) -> float:
    """The CPUs Ray sees in a RayCluster spec: each group's ``num-cpus`` start parameter, else its Ray
    container's CPU request, times its replicas."""
    def cpus(group: dict) -> float:
        value = group.get("rayStartParams", {}).get("num-cpus")
        if value is None:
            value = group["template"]["spec"]["containers"][0]["resources"]["requests"]["cpu"]
        value = str(value)
        return float(value[:-1]) / 1000 if value.endswith("m") else float(value)

    groups = cluster.get("workerGroupSpecs", [])
    return cpus(cluster["headGroupSpec"]) + sum(g.get("replicas", 1) * cpus(g) for g in groups)


def test_rayservice_manifest_holds_a_valid_serve_config():
    from ray.serve.schema import ServeDeploySchema

    doc = load(KUBERAY / "rayservice.yaml")
    assert doc["apiVersion"] == "ray.io/v1" and doc["kind"] == "RayService" and doc["metadata"]["name"]
    serve = yaml.safe_load(doc["spec"]["serveConfigV2"])
    schema = ServeDeploySchema.model_validate(serve)  # Ray Serve's own config schema
    paths = [a.import_path for a in schema.applications]
    assert paths == ["vlndist.serve.ray_app:build_app"]
    for app in serve["applications"]:
        if app.get("runtime_env"):
            check_runtime_env(app["runtime_env"], f"serveConfigV2 application {app['name']}")
    _cluster_groups(doc["spec"]["rayClusterConfig"], "RayService rayClusterConfig")


def test_serve_import_path_resolves():
    import importlib

    module, attr = "vlndist.serve.ray_app:build_app".split(":")
    assert callable(getattr(importlib.import_module(module), attr))


def test_serve_yaml_parses_as_a_serve_config():
    from ray.serve.schema import ServeDeploySchema

    path = DEPLOY / "serve.yaml"
    assert path.is_file(), "deploy/serve.yaml is missing"
    schema = ServeDeploySchema.model_validate(load(path))
    assert all(a.import_path for a in schema.applications)


def test_submit_script_is_valid_bash_and_prints_usage():
    script = DEPLOY / "submit.sh"
    assert os.access(script, os.X_OK), "deploy/submit.sh must be executable"
    subprocess.run(["bash", "-n", str(script)], check=True)
    p = subprocess.run([str(script)], capture_output=True, text=True, timeout=30)
    assert p.returncode == 2 and "CONFIG" in p.stderr
    p = subprocess.run([str(script), "configs/no-such.yaml"], capture_output=True, text=True, timeout=30)
    assert p.returncode == 2 and "no-such.yaml" in p.stderr


def test_dockerfile_uses_the_manifests_ray_version():
    import ray

    text = (DEPLOY / "Dockerfile").read_text()
    assert f"rayproject/ray:{ray.__version__}" in text
    for rel in ("deploy/requirements.txt", "pyproject.toml"):
        assert rel in text
