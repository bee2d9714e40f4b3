# The tiny models of `make demo`, on the CPU:   serve run serve/config.yaml   (from the repository root)
# Relative paths are resolved against the directory `serve run` is started in. Formats: docs/SERVING.md.
proxy_location: HeadOnly
http_options:
  host: 127.0.0.1          # loopback only; another host needs EMPIRE_API_KEY (docs/SERVING.md, "Keys")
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
      # Queues: max_ongoing_requests per replica, max_queued_requests per caller; past them, 503 + Retry-After.
      # shutdown_wait_s: how often a stopping replica looks whether its last requests are done (Serve's
      # graceful_shutdown_wait_loop_s, 2 s unless set); one machine's replicas are told at once.
      planner_deployment: {replicas: 1, cpus: 0.5, gpus: 0, max_batch_size: 8, batch_wait_s: 0.01, threads: 1,
                           max_ongoing_requests: 16, max_queued_requests: 48, shutdown_wait_s: 0.25}
      actor_deployment: {replicas: 1, cpus: 0.5, gpus: 0, max_batch_size: 8, batch_wait_s: 0.01, threads: 1,
                         max_ongoing_requests: 16, max_queued_requests: 48, shutdown_wait_s: 0.25}
      ingress: {replicas: 1, cpus: 0.1, max_ongoing_requests: 64, max_queued_requests: 64, shutdown_wait_s: 0.25}
      # Sized from bench_serve.py's measured throughput (docs/SERVING.md, "Admission control").
      admission: {max_forecasts: 16, deadline_s: 20, retry_after_s: 1}
      # The key is never in the config: EMPIRE_API_KEY, or a file (api_key_file). allow_unauthenticated: true
      # serves a host that is not loopback without one.
      auth: {api_key_file: null, allow_unauthenticated: false}
      limits: {max_body_bytes: 16777216, max_image_side: 4096, max_caption_chars: 2000, max_samples: 32}
