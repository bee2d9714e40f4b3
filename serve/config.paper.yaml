# The paper's models on GPU nodes (one GPU per planner and actor replica):
#   serve deploy serve/config.paper.yaml --address http://HEAD:8265
# Paths must exist on every node (shared storage). Formats: docs/SERVING.md.
proxy_location: EveryNode
http_options:
  host: 0.0.0.0              # behind your own gateway; the app has no authentication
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
      planner_deployment: {replicas: 2, cpus: 4, gpus: 1, max_batch_size: 16, batch_wait_s: 0.02}
      actor_deployment: {replicas: 1, cpus: 4, gpus: 1, max_batch_size: 32, batch_wait_s: 0.01}
      ingress: {replicas: 2, cpus: 1}
      limits: {max_body_bytes: 16777216, max_image_side: 4096, max_caption_chars: 2000, max_samples: 32}
