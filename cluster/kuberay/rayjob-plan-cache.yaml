# The frozen planner's plan for every training and test window, one planner per A40.
#   kubectl apply -f cluster/kuberay/rayjob-plan-cache.yaml     (submits to the RayCluster `empire`)
# Rerunning the same RayJob resumes: every job skips what its output already holds.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: empire-plan-cache
spec:
  clusterSelector:
    ray.io/cluster: empire         # cluster/kuberay/raycluster.yaml
  entrypoint: >-
    python jobs/plan_cache.py --config paper --dataset /data/empire651k-annotated --planner /runs/stage1/planner --out /data/plan-cache plan_cache.splits=[part1,part2,part3,part4,part5,test]
  runtimeEnvYAML: |
    working_dir: /app
    env_vars:
      MLFLOW_TRACKING_URI: http://mlflow.empire.svc:5000
  submissionMode: K8sJobMode
