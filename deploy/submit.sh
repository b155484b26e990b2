#!/usr/bin/env bash
# Submit a vlndist training job to a Ray cluster through the job API (docs/CLUSTER.md).
#
#   deploy/submit.sh CONFIG --out ABS_RUN_DIR [--set key=value ...] [--resume]
#
# Environment:
#   RAY_ADDRESS          the cluster's dashboard (job API) address, default http://127.0.0.1:8265
#   VLNDIST_RUNS, VLNDIST_CACHE, VLNDIST_R2R_DIR, MLFLOW_TRACKING_URI
#                        passed to the job's runtime env when set here (absolute paths, shared by the nodes)
#   VLNDIST_NO_PIP=1     do not install deploy/requirements.txt in the job (the image has the packages)
#   VLNDIST_NO_WAIT=1    return after submitting (follow with: ray job logs --follow JOB_ID)
#   VLNDIST_LEARNER_GPUS GPUs to reserve for the job's entrypoint, where the learner runs (default 0);
#                        with learner_device=auto (the default) the learner then trains on that GPU
#   VLNDIST_SUBMIT_ARGS  more `ray job submit` options, e.g. "--entrypoint-num-cpus 2 --submission-id my-run"
set -euo pipefail
cd "$(dirname "$0")/.."
if [[ $# -lt 1 || "$1" == -* ]]; then
  sed -n '2,16p' "$0" | sed 's/^# \{0,1\}//' >&2
  exit 2
fi
config=$1
shift
[[ -f "$config" ]] || { echo "deploy/submit.sh: config file not found: $config" >&2; exit 2; }
address=${RAY_ADDRESS:-http://127.0.0.1:8265}
runtime_env=$(python - <<'PY'
import json, os, yaml

env = yaml.safe_load(open("deploy/runtime_env.yaml"))
if os.environ.get("VLNDIST_NO_PIP") == "1":
    env.pop("pip", None)
for k in ("VLNDIST_RUNS", "VLNDIST_CACHE", "VLNDIST_R2R_DIR", "MLFLOW_TRACKING_URI"):
    if os.environ.get(k):
        env.setdefault("env_vars", {})[k] = os.environ[k]
print(json.dumps(env))
PY
)
gpu_flag=()
[[ "${VLNDIST_LEARNER_GPUS:-0}" != "0" ]] && gpu_flag=(--entrypoint-num-gpus "$VLNDIST_LEARNER_GPUS")
wait_flag=()
[[ "${VLNDIST_NO_WAIT:-0}" == "1" ]] && wait_flag=(--no-wait)
# shellcheck disable=SC2086  # VLNDIST_SUBMIT_ARGS is a list of options
exec ray job submit --address "$address" --runtime-env-json "$runtime_env" "${wait_flag[@]}" "${gpu_flag[@]}" ${VLNDIST_SUBMIT_ARGS:-} \
  -- python -m learner --config "$config" "$@"
