# Map distribution, option 2: a ReadOnlyMany volume, filled once (by a Job or by hand) and mounted
# read-only at /maps by every replica. No per-pod download, but it needs a storage class with
# ReadOnlyMany (NFS, CephFS, EFS, Filestore, or a PV cloned from a snapshot), and a map update is
# a new volume: write the new version to a new PVC and point the Deployment at it (rolling update).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
bases:
  - ../../base
resources:
  - pvc.yaml
patchesStrategicMerge:
  - deployment-maps-pvc.yaml
