# Stage II, Learn to Act: the DiT-B actor on the cached plans, 8 x A40.
#   kubectl apply -f cluster/kuberay/rayjob-stage2.yaml     (submits to the RayCluster `empire`)
# Rerunning the same RayJob resumes: every job skips what its output already holds.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: empire-stage2
spec:
  clusterSelector:
    ray.io/cluster: empire         # cluster/kuberay/raycluster.yaml
  entrypoint: >-
    python jobs/stage2.py --config paper --dataset /data/empire651k-annotated --plans /data/plan-cache --planner /runs/stage1/planner --out /runs/stage2 --mano-dir /models/mano
  runtimeEnvYAML: |
    working_dir: /app
    env_vars:
      MLFLOW_TRACKING_URI: http://mlflow.empire.svc:5000
  submissionMode: K8sJobMode
