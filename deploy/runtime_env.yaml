# Ray runtime environment of a vlndist job:  ray job submit --runtime-env deploy/runtime_env.yaml ...
# (deploy/submit.sh adds the env_vars below from your shell). Paths are relative to the repository root,
# where the job is submitted from.
working_dir: .
# never uploaded: the virtualenv, runs, generated data, caches (the upload is the source, about 3 MB)
excludes:
  - .venv/
  - runs/
  - data/
  - mlruns/
  - .git/
  - .pytest_cache/
  - __pycache__/
  - "*.pyc"
  - "*.egg-info/"
# The packages a job needs on top of the Ray image (rayproject/ray:2.61.0-py311 ships ray, numpy, pyyaml):
# a path, which Ray reads where the job is submitted; each node installs the list once (cached). Drop it
# (deploy/submit.sh: VLNDIST_NO_PIP=1) when the image has them (deploy/Dockerfile). The code itself
# (vlndist/, actors/, learner/) travels as the working directory.
pip: deploy/requirements.txt
env_vars:
  PYTHONUNBUFFERED: "1"
  OMP_NUM_THREADS: "1"  # torch threads are set per role by the config (torch_threads, worker_threads)
  # Set by deploy/submit.sh from the submitting shell when present, and by the KubeRay manifests:
  #   VLNDIST_RUNS          absolute run root on shared storage (or pass --out ABS_DIR)
  #   VLNDIST_CACHE         absolute cache (synthetic worlds, feature caches)
  #   VLNDIST_R2R_DIR       absolute R2R data directory, for configs with data: ${VLNDIST_R2R_DIR}
  #   MLFLOW_TRACKING_URI   http://mlflow.HOST:5000 (a tracking server, deploy/mlflow/README.md)
