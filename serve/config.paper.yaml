# The paper's models on GPU nodes (one GPU per planner and actor replica):
#   EMPIRE_API_KEY=... serve deploy serve/config.paper.yaml --address http://HEAD:8265
# Paths must exist on every node (shared storage). Formats: docs/SERVING.md.
proxy_location: EveryNode
http_options:
  host: 0.0.0.0              # not loopback: the service starts only with a key (EMPIRE_API_KEY on every node)
  port: 8000
applications:
  - name: empire
    route_prefix: /
    import_path: serve.app:build_app
    args:
      planner: /runs/stage1/planner
      actor: /runs/stage2/actor
      mano_dir: /models/mano
      depth_model: /models/da3-metric-large   # Depth Anything 3 metric large, a local copy on each node
      bf16: true
      euler_steps: 4
      cfg_scale: 0.0
      planner_deployment: {replicas: 2, cpus: 4, gpus: 1, max_batch_size: 16, batch_wait_s: 0.02,
                           max_ongoing_requests: 32, max_queued_requests: 128}
      actor_deployment: {replicas: 1, cpus: 4, gpus: 1, max_batch_size: 32, batch_wait_s: 0.01,
                         max_ongoing_requests: 64, max_queued_requests: 128}
      ingress: {replicas: 2, cpus: 1, max_ongoing_requests: 96, max_queued_requests: 64}
      # Per ingress replica; size from bench_serve.py's throughput on the cluster (docs/SERVING.md).
      admission: {max_forecasts: 64, deadline_s: 10, retry_after_s: 1}
      auth: {api_key_file: null, allow_unauthenticated: false}   # the key: EMPIRE_API_KEY, never here
      limits: {max_body_bytes: 16777216, max_image_side: 4096, max_caption_chars: 2000, max_samples: 32}
