# KubeRay RayCluster for the pipeline: a CPU head and a group of 8 x A40 workers.
#   kubectl apply -f cluster/kuberay/raycluster.yaml
# The image holds this checkout at /app with its environment (README, "GPU clusters"); the
# PersistentVolumeClaims hold EgoDex and the datasets (/data), MANO and the checkpoints users
# bring (/models), and every run's output (/runs). The RayJobs (rayjob-*.yaml) submit to it.
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: empire
spec:
  rayVersion: "2.61.0"
  enableInTreeAutoscaling: true
  headGroupSpec:
    rayStartParams: {dashboard-host: 0.0.0.0, num-cpus: "16", num-gpus: "0"}
    template:
      spec:
        containers:
          - name: ray-head
            image: registry.example.com/empire:latest   # replace: your build of this checkout
            workingDir: /app
            resources:
              limits: {cpu: "16", memory: 64Gi}
              requests: {cpu: "16", memory: 64Gi}
            ports:
              - {containerPort: 6379, name: gcs}
              - {containerPort: 8265, name: dashboard}
              - {containerPort: 8000, name: serve}
            volumeMounts: &mounts
              - {name: data, mountPath: /data}
              - {name: models, mountPath: /models}
              - {name: runs, mountPath: /runs}
        volumes: &volumes
          - {name: data, persistentVolumeClaim: {claimName: empire-data}}
          - {name: models, persistentVolumeClaim: {claimName: empire-models}}
          - {name: runs, persistentVolumeClaim: {claimName: empire-runs}}
  workerGroupSpecs:
    - groupName: a40
      replicas: 2
      minReplicas: 1
      maxReplicas: 2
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
                requests: {cpu: "64", memory: 480Gi, nvidia.com/gpu: "8"}
              volumeMounts: *mounts
          volumes: *volumes
