# GPU nodes: the CUDA image (deploy/Dockerfile.cuda), one nvidia.com/gpu per pod (nvidia device
# plugin), scheduled onto GPU nodes only. One GPU serves far more than one CPU pod, so fewer
# replicas; the HPA still scales on CPU (decode, matching and RANSAC stay on the CPU).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
bases:
  - ../../base
patchesStrategicMerge:
  - deployment-gpu.yaml
  - hpa-gpu.yaml
images:
  - name: sensloc
    newName: ghcr.io/sensloc/sensloc
    newTag: 0.1.0-cuda
