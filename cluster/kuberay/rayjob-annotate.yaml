# Captions, plans and the consistency filter with vLLM engines on the cluster's GPUs.
#   kubectl apply -f cluster/kuberay/rayjob-annotate.yaml     (submits to the RayCluster `empire`)
# Rerunning the same RayJob resumes: every job skips what its output already holds.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: empire-annotate
spec:
  clusterSelector:
    ray.io/cluster: empire         # cluster/kuberay/raycluster.yaml
  entrypoint: >-
    python jobs/annotate.py --config paper --dataset /data/empire651k --out /data/empire651k-annotated annotate.backend=vllm annotate.vllm_engines=5 annotate.caption_model=/models/Qwen2.5-VL-7B-Instruct annotate.consistency_model=/models/Qwen3-30B-A3B-Instruct-2507
  runtimeEnvYAML: |
    working_dir: /app
    env_vars:
      MLFLOW_TRACKING_URI: http://mlflow.empire.svc:5000
  submissionMode: K8sJobMode
