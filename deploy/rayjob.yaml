# evoctl on Kubernetes: a KubeRay RayJob that brings up a Ray cluster, runs `evoctl train` as its job, and tears
# the cluster down when the run ends. Needs the KubeRay operator (v1 CRDs; v1.2.0 or later for backoffLimit), an
# image with the project installed (deploy/Dockerfile), and the two claims of deploy/volumes.yaml:
#
#   docker build -f deploy/Dockerfile -t REGISTRY/evoctl:0.1.0 . && docker push REGISTRY/evoctl:0.1.0
#   kubectl apply -f deploy/volumes.yaml
#   kubectl apply -f deploy/rayjob.yaml
#   kubectl logs -f job/evoctl-train              # the submitter's view of the job's output
#
# Checkpoints go to the claim `evoctl-runs`, mounted on the head at /runs (the driver runs there), so a run
# outlives its cluster. A failed job is retried up to backoffLimit times, each time on a new RayCluster with the
# same entrypoint: `evoctl train CONFIG --run-dir /runs/...` continues the run in that directory from its newest
# checkpoint (and refuses, exit 2, if the directory holds a run of another config).
#
# Multi-host GPU determinism: every Ray node mounts the claim `evoctl-cache` (ReadWriteMany) at /cache and runs
# with JAX_COMPILATION_CACHE_DIR=/cache/jax, so all processes load the executables (and XLA's autotuning
# results) the first compile stored there; see deploy/README.md, "GPU runs and determinism".
#
# Token authentication (authOptions, KubeRay v1.5.1 or later): the operator creates a Secret holding a random token
# and sets RAY_AUTH_MODE=token and RAY_AUTH_TOKEN (from that Secret) in every Ray container and in the submitter,
# so every request to the GCS, the dashboard and its job API needs the token. Reach the dashboard with
# `kubectl port-forward svc/<raycluster>-head-svc 8265:8265` and the token (deploy/README.md).
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: evoctl-train
spec:
  entrypoint: evoctl train /home/ray/evoctl/configs/reacher1d.yaml --run-dir /runs/reacher1d-s0
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600
  backoffLimit: 2
  rayClusterSpec:
    rayVersion: "2.61.0"
    authOptions:
      mode: token
    headGroupSpec:
      # KubeRay's submitter reaches the job server through the head's ClusterIP service, so the dashboard listens
      # on the pod's address, not 127.0.0.1, and takes only requests with the token; the service is not exposed
      # outside the cluster (`kubectl port-forward`, never a LoadBalancer or an Ingress).
      rayStartParams:
        dashboard-host: "0.0.0.0"
        num-cpus: "2"
      template:
        spec:
          containers:
            - name: ray-head
              image: REGISTRY/evoctl:0.1.0
              env:
                - {name: JAX_COMPILATION_CACHE_DIR, value: /cache/jax}
              resources:
                requests: {cpu: "2", memory: 8Gi}
                limits: {cpu: "2", memory: 8Gi}
              volumeMounts:
                - {name: runs, mountPath: /runs}
                - {name: cache, mountPath: /cache}
          volumes:
            - name: runs
              persistentVolumeClaim: {claimName: evoctl-runs}
            - name: cache
              persistentVolumeClaim: {claimName: evoctl-cache}
    workerGroupSpecs:
      - groupName: gpu
        # KubeRay does not pass changes of a RayJob's rayClusterSpec to its running RayCluster: to scale a running
        # job, patch the RayCluster named in the RayJob's .status.rayClusterName (deploy/README.md, "Kubernetes").
        # The pool uses new nodes from the generation after their workers have compiled.
        replicas: 2
        minReplicas: 0
        maxReplicas: 8
        rayStartParams: {}
        template:
          spec:
            containers:
              - name: ray-worker
                image: REGISTRY/evoctl:0.1.0
                env:
                  - {name: JAX_COMPILATION_CACHE_DIR, value: /cache/jax}
                resources:
                  requests: {cpu: "8", memory: 32Gi, nvidia.com/gpu: "1"}
                  limits: {cpu: "8", memory: 32Gi, nvidia.com/gpu: "1"}
                volumeMounts:
                  - {name: cache, mountPath: /cache}
            volumes:
              - name: cache
                persistentVolumeClaim: {claimName: evoctl-cache}
