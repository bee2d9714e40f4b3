# The tiny models of `make demo`, on the CPU:   serve run serve/config.yaml   (from the repository root)
# Relative paths are resolved against the directory `serve run` is started in. Formats: docs/SERVING.md.
proxy_location: HeadOnly
http_options:
  host: 127.0.0.1          # loopback only; set 0.0.0.0 to serve other machines
  port: 8000
applications:
  - name: empire
    route_prefix: /
    import_path: serve.app:build_app
    args:
      planner: runs/demo/stage1/planner
      actor: runs/demo/stage2/actor
      mano_dir: runs/demo/mano
      depth_model: runs/demo/depth_encoder
      bf16: true                 # on GPU replicas only
      planner_deployment: {replicas: 1, cpus: 0.5, gpus: 0, max_batch_size: 8, batch_wait_s: 0.01, threads: 1}
      actor_deployment: {replicas: 1, cpus: 0.5, gpus: 0, max_batch_size: 8, batch_wait_s: 0.01, threads: 1}
      ingress: {replicas: 1, cpus: 0.1}
      limits: {max_body_bytes: 16777216, max_image_side: 4096, max_caption_chars: 2000, max_samples: 32}
