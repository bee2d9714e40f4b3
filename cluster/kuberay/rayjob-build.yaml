# The dataset build (EMPIRE-651K): 96 MANO-fit actors on the workers' CPUs, 8 depth actors on GPUs.
#   kubectl apply -f cluster/kuberay/rayjob-build.yaml     (submits to the RayCluster `empire`)
# Rerunning the same RayJob resumes: every job skips what its output already holds.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: empire-build
spec:
  clusterSelector:
    ray.io/cluster: empire         # cluster/kuberay/raycluster.yaml
  entrypoint: >-
    python jobs/build_dataset.py --config paper --data-root /data/egodex --out /data/empire651k --mano-dir /models/mano --depth-model /models/da3-metric-large data.fit_workers=96 data.depth_workers=8 data.depth_gpus=1 data.cpus_per_actor=1
  runtimeEnvYAML: |
    working_dir: /app
    env_vars:
      MLFLOW_TRACKING_URI: http://mlflow.empire.svc:5000
  submissionMode: K8sJobMode
