# KubeRay RayService for the Serve app (planner and actor deployments behind the HTTP ingress).
#   kubectl apply -f cluster/kuberay/rayservice.yaml
# serveConfigV2 holds serve/config.paper.yaml's application (tests/test_cluster.py checks they
# are the same); the bundles are the pipeline's outputs on the shared /runs volume.
# The API key comes from the Secret empire-api-key (every pod's EMPIRE_API_KEY; without it the
# app refuses to start, its host being 0.0.0.0):
#   kubectl create secret generic empire-api-key --from-literal=api-key="$(openssl rand -hex 32)"
# The probes ask the app's own health routes (docs/SERVING.md, "Health"): answered by the
# ingress from what it holds, without the key and never behind the request queue, so a service
# under load is neither restarted nor taken out of the Service.
apiVersion: ray.io/v1
kind: RayService
metadata:
  name: empire-serve
spec:
  serveConfigV2: |
    applications:
    - name: empire
      route_prefix: /
      import_path: serve.app:build_app
      args:
        planner: /runs/stage1/planner
        actor: /runs/stage2/actor
        mano_dir: /models/mano
        depth_model: /models/da3-metric-large
        bf16: true
        euler_steps: 4
        cfg_scale: 0.0
        planner_deployment: {replicas: 2, cpus: 4, gpus: 1, max_batch_size: 16, batch_wait_s: 0.02,
                             max_ongoing_requests: 32, max_queued_requests: 128}
        actor_deployment: {replicas: 1, cpus: 4, gpus: 1, max_batch_size: 32, batch_wait_s: 0.01,
                           max_ongoing_requests: 64, max_queued_requests: 128}
        ingress: {replicas: 2, cpus: 1, max_ongoing_requests: 96, max_queued_requests: 64}
        admission: {max_forecasts: 64, deadline_s: 10, retry_after_s: 1}
        auth: {api_key_file: null, allow_unauthenticated: false}
        limits: {max_body_bytes: 16777216, max_image_side: 4096, max_caption_chars: 2000, max_samples: 32}
  rayClusterConfig:
    rayVersion: "2.61.0"
    headGroupSpec:
      rayStartParams: {dashboard-host: 0.0.0.0, num-cpus: "8", num-gpus: "0"}
      template:
        spec:
          containers:
            - name: ray-head
              image: registry.example.com/empire:latest
              workingDir: /app
              resources:
                limits: {cpu: "8", memory: 32Gi}
              ports:
                - {containerPort: 8000, name: serve}
              env: &env
                - name: EMPIRE_API_KEY
                  valueFrom: {secretKeyRef: {name: empire-api-key, key: api-key}}
              # Up to 15 min for Ray, the deployment and the models; then liveness (200 while the
              # models load or serve, 503 once one failed to load) and readiness (both loaded).
              startupProbe: &startup {httpGet: {path: /healthz, port: 8000}, periodSeconds: 10, failureThreshold: 90}
              livenessProbe: &liveness
                {httpGet: {path: /healthz, port: 8000}, periodSeconds: 10, timeoutSeconds: 2, failureThreshold: 6}
              readinessProbe: &readiness
                {httpGet: {path: /healthz/ready, port: 8000}, periodSeconds: 5, timeoutSeconds: 2, failureThreshold: 3}
              volumeMounts: &mounts
                - {name: models, mountPath: /models}
                - {name: runs, mountPath: /runs}
          volumes: &volumes
            - {name: models, persistentVolumeClaim: {claimName: empire-models}}
            - {name: runs, persistentVolumeClaim: {claimName: empire-runs}}
    workerGroupSpecs:
      - groupName: a40
        replicas: 1
        minReplicas: 1
        maxReplicas: 1
        rayStartParams: {num-cpus: "64", num-gpus: "8"}
        template:
          spec:
            nodeSelector: {nvidia.com/gpu.product: NVIDIA-A40}
            containers:
              - name: ray-worker
                image: registry.example.com/empire:latest
                workingDir: /app
                resources:
                  limits: {cpu: "64", memory: 480Gi, nvidia.com/gpu: "8"}
                ports:
                  - {containerPort: 8000, name: serve}
                env: *env
                startupProbe: *startup
                livenessProbe: *liveness
                readinessProbe: *readiness
                volumeMounts: *mounts
            volumes: *volumes
