# Cluster image for vlndist (KubeRay RayJob / RayService in deploy/kuberay/): the Ray image plus the
# packages and this checkout, so jobs need no working_dir upload and no per-job pip install.
#   docker build -f deploy/Dockerfile -t REGISTRY/vlndist:0.1.0 .
FROM rayproject/ray:2.61.0-py311-cpu
WORKDIR /home/ray/vlndist
COPY deploy/requirements.txt deploy/requirements.txt
RUN pip install --no-cache-dir -r deploy/requirements.txt
COPY pyproject.toml README.md ./
COPY vlndist vlndist
COPY actors actors
COPY learner learner
COPY configs configs
COPY deploy deploy
RUN pip install --no-cache-dir --no-deps -e .
ENV PYTHONUNBUFFERED=1 OMP_NUM_THREADS=1
