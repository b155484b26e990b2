# Ray Serve config for the vlndist policy server (docs/SERVING.md).
#   serve run deploy/serve.yaml            # local Ray, foreground
#   serve deploy deploy/serve.yaml         # a running cluster (RAY_ADDRESS / --address)
# Set applications[0].args.checkpoint to a run directory (or model_uri: models:/NAME@ALIAS) visible to the
# replicas. VLNDIST_STATE_SECRET / VLNDIST_API_TOKEN are read where the builder runs (put them in
# runtime_env.env_vars for `serve deploy`); with no secret one is generated at deploy time for all replicas.
proxy_location: EveryNode
http_options:
  host: 127.0.0.1   # loopback unless told otherwise
  port: 8000
  request_timeout_s: 30      # a request not answered within it: 408 (a whole /v1/navigate episode included)
  keep_alive_timeout_s: 5    # close a connection idle this long after a response (Ray's default 90; behind a
                             # load balancer keep it above the balancer's idle timeout)
applications:
  - name: vlndist
    route_prefix: /
    import_path: vlndist.serve.ray_app:build_app
    args:
      checkpoint: runs/quickstart        # RUN/policy/ as written by `vlndist train`
      # model_uri: models:/vlndist@champion
      # data: /path/to/data              # default: `data:` in RUN/config.yaml
      num_replicas: 1                    # one replica per core on a cluster
      num_cpus: 1
      max_batch_size: 32                 # @serve.batch; 1 turns batching off
      batch_wait_timeout_s: 0.002
      torch_threads: 1
      body_timeout_s: 10                 # a body must arrive whole within it, else 408
      max_ongoing_requests: 128          # requests one replica runs at once
      max_queued_requests: 256           # requests waiting for a replica; over it: 503
