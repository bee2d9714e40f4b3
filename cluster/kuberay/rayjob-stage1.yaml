# Stage I, Learn to Plan: 8 x A40, ZeRO-2, bf16.
#   kubectl apply -f cluster/kuberay/rayjob-stage1.yaml     (submits to the RayCluster `empire`)
# Rerunning the same RayJob resumes: every job skips what its output already holds.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: empire-stage1
spec:
  clusterSelector:
    ray.io/cluster: empire         # cluster/kuberay/raycluster.yaml
  entrypoint: >-
    python jobs/stage1.py --config paper --dataset /data/empire651k-annotated --out /runs/stage1 --base /models/paligemma2-3b-mix-224
  runtimeEnvYAML: |
    working_dir: /app
    env_vars:
      MLFLOW_TRACKING_URI: http://mlflow.empire.svc:5000
  submissionMode: K8sJobMode
