# The paper's protocol on the test split: K = 8, best-of-8 beside the deployable medoid.
#   kubectl apply -f cluster/kuberay/rayjob-evaluate.yaml     (submits to the RayCluster `empire`)
# Rerunning the same RayJob resumes: every job skips what its output already holds.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: empire-evaluate
spec:
  clusterSelector:
    ray.io/cluster: empire         # cluster/kuberay/raycluster.yaml
  entrypoint: >-
    python jobs/evaluate.py --config paper --dataset /data/empire651k-annotated --actor /runs/stage2/actor --mano-dir /models/mano --depth-model /models/da3-metric-large --out /runs/evaluation
  runtimeEnvYAML: |
    working_dir: /app
    env_vars:
      MLFLOW_TRACKING_URI: http://mlflow.empire.svc:5000
  submissionMode: K8sJobMode
