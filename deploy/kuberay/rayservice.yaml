# KubeRay RayService: the trained policy behind Ray Serve (vlndist.serve.ray_app:build_app), with
# zero-downtime upgrades when serveConfigV2 changes (docs/CLUSTER.md).
#   kubectl apply -f deploy/kuberay/rayservice.yaml
#   kubectl port-forward svc/vlndist-serve-serve-svc 8000 && curl localhost:8000/healthz
# serveConfigV2 is deploy/serve.yaml with cluster paths: the checkpoint is a run directory on the shared
# volume that the RayJob of rayjob.yaml wrote (or a models:/ URI from the MLflow registry).
apiVersion: ray.io/v1
kind: RayService
metadata:
  name: vlndist-serve
  labels: {app: vlndist, role: serve}
spec:
  serviceUnhealthySecondThreshold: 900
  deploymentUnhealthySecondThreshold: 300
  serveConfigV2: |
    proxy_location: EveryNode
    http_options:
      host: 0.0.0.0
      port: 8000
      request_timeout_s: 30   # 408 past it; keep_alive_timeout_s stays Ray's 90 s, above a load balancer's idle timeout
    applications:
      - name: vlndist
        route_prefix: /
        import_path: vlndist.serve.ray_app:build_app
        runtime_env:
          env_vars:
            VLNDIST_CACHE: /mnt/vlndist/cache
            MLFLOW_TRACKING_URI: http://mlflow.vlndist.svc.cluster.local:5000
        args:
          checkpoint: /mnt/vlndist/runs/quickstart
          num_replicas: 2
          num_cpus: 1
          max_batch_size: 32
          batch_wait_timeout_s: 0.002
          torch_threads: 1
  rayClusterConfig:
    rayVersion: "2.61.0"
    headGroupSpec:
      rayStartParams:
        dashboard-host: "0.0.0.0"
        num-cpus: "0"
      template:
        spec:
          containers:
            - name: ray-head
              image: vlndist:0.1.0
              env:
                - name: VLNDIST_STATE_SECRET  # one secret for every replica, kept across redeploys
                  valueFrom:
                    secretKeyRef: {name: vlndist-serve, key: state-secret}
                - name: VLNDIST_API_TOKEN
                  valueFrom:
                    secretKeyRef: {name: vlndist-serve, key: api-token, optional: true}
              resources:
                requests: {cpu: "2", memory: 4Gi}
                limits: {cpu: "2", memory: 4Gi}
              ports:
                - {containerPort: 6379, name: gcs-server}
                - {containerPort: 8265, name: dashboard}
                - {containerPort: 10001, name: client}
                - {containerPort: 8000, name: serve}
              volumeMounts:
                - {name: shared, mountPath: /mnt/vlndist}
          volumes:
            - name: shared
              persistentVolumeClaim: {claimName: vlndist-shared}
    workerGroupSpecs:
      - groupName: serve
        replicas: 2
        minReplicas: 1
        maxReplicas: 6
        rayStartParams: {}
        template:
          spec:
            containers:
              - name: ray-worker
                image: vlndist:0.1.0
                env:  # the application builder may run on any node
                  - name: VLNDIST_STATE_SECRET
                    valueFrom:
                      secretKeyRef: {name: vlndist-serve, key: state-secret}
                  - name: VLNDIST_API_TOKEN
                    valueFrom:
                      secretKeyRef: {name: vlndist-serve, key: api-token, optional: true}
                resources:
                  requests: {cpu: "2", memory: 4Gi}
                  limits: {cpu: "2", memory: 4Gi}
                volumeMounts:
                  - {name: shared, mountPath: /mnt/vlndist}
            volumes:
              - name: shared
                persistentVolumeClaim: {claimName: vlndist-shared}
