# The claims deploy/rayjob.yaml mounts: `kubectl apply -f deploy/volumes.yaml` once, before the RayJob; they outlive
# it (deleting the RayJob leaves them and what they hold).
#
# evoctl-runs: run directories (config, checkpoints, metrics), mounted on the head only.
# evoctl-cache: JAX's persistent compilation cache, mounted on every Ray node at the same path, so it needs
#   ReadWriteMany: a storage class backed by a shared filesystem (an NFS, EFS, Filestore or Azure Files CSI
#   driver). Set storageClassName to such a class where the cluster's default one is ReadWriteOnce only.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: evoctl-runs
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests: {storage: 20Gi}
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: evoctl-cache
spec:
  accessModes: [ReadWriteMany]
  # storageClassName: SHARED_STORAGE_CLASS
  resources:
    requests: {storage: 20Gi}
