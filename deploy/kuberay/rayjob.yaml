# KubeRay RayJob: one training run on its own Ray cluster, torn down when the job ends (docs/CLUSTER.md).
#   kubectl apply -f deploy/kuberay/rayjob.yaml && kubectl get rayjob vlndist-train -w
# Needs: the image built from deploy/Dockerfile, a ReadWriteMany volume claim `vlndist-shared` (runs,
# cache and data, the same absolute paths on every pod) and the MLflow server of deploy/mlflow/README.md.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: vlndist-train
  labels: {app: vlndist, role: train}
spec:
  # the learner is the job's driver; --out is absolute on the shared volume. worker_cpus / evaluator_cpus
  # unset: the 4 rollout workers and 2 evaluators are fitted to the worker pods' CPUs (2 x 2: 0.66 each)
  entrypoint: >-
    python -m learner --config configs/quickstart.yaml --out /mnt/vlndist/runs/quickstart
    --set workers=4 --set envs=32
  runtimeEnvYAML: |
    env_vars:
      VLNDIST_RUNS: /mnt/vlndist/runs
      VLNDIST_CACHE: /mnt/vlndist/cache
      VLNDIST_R2R_DIR: /mnt/vlndist/data/r2r
      MLFLOW_TRACKING_URI: http://mlflow.vlndist.svc.cluster.local:5000
      OMP_NUM_THREADS: "1"
  # A GPU for the learner: uncomment, and give the head pod `nvidia.com/gpu: 1` (limits) and
  # rayStartParams num-gpus: "1"; the learner (learner_device=auto) then trains on it.
  # entrypointNumGpus: 1
  submissionMode: K8sJobMode
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600
  activeDeadlineSeconds: 86400
  backoffLimit: 0
  rayClusterSpec:
    rayVersion: "2.61.0"
    headGroupSpec:
      rayStartParams:
        dashboard-host: "0.0.0.0"
        num-cpus: "0"  # no actors on the head: its cores are the learner's (the job driver runs here)
      template:
        spec:
          containers:
            - name: ray-head
              image: vlndist:0.1.0
              resources:
                requests: {cpu: "4", memory: 8Gi}
                limits: {cpu: "4", memory: 8Gi}
              ports:
                - {containerPort: 6379, name: gcs-server}
                - {containerPort: 8265, name: dashboard}
                - {containerPort: 10001, name: client}
              volumeMounts:
                - {name: shared, mountPath: /mnt/vlndist}
          volumes:
            - name: shared
              persistentVolumeClaim: {claimName: vlndist-shared}
    workerGroupSpecs:
      - groupName: rollout
        replicas: 2
        minReplicas: 1
        maxReplicas: 8
        rayStartParams: {}
        template:
          spec:
            containers:
              - name: ray-worker
                image: vlndist:0.1.0
                resources:
                  requests: {cpu: "2", memory: 4Gi}
                  limits: {cpu: "2", memory: 4Gi}
                volumeMounts:
                  - {name: shared, mountPath: /mnt/vlndist}
            volumes:
              - name: shared
                persistentVolumeClaim: {claimName: vlndist-shared}
  submitterPodTemplate:
    spec:
      restartPolicy: Never
      containers:
        - name: ray-job-submitter
          image: vlndist:0.1.0
          resources:
            requests: {cpu: 200m, memory: 256Mi}
            limits: {cpu: "1", memory: 1Gi}
