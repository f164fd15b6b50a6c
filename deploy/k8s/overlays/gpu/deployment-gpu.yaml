apiVersion: apps/v1
kind: Deployment
metadata:
  name: sensloc
spec:
  replicas: 1
  template:
    spec:
      nodeSelector:
        nvidia.com/gpu.present: "true"
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      containers:
        - name: sensloc
          livenessProbe:
            # CUDA context creation + cuDNN autotune make the first inference slower.
            initialDelaySeconds: 30
          resources:
            # CUDA libraries add host memory (measure on the target GPU node; see deploy/README.md).
            requests:
              cpu: "2"
              memory: 2Gi
              nvidia.com/gpu: 1
            limits:
              cpu: "4"
              memory: 3Gi
              nvidia.com/gpu: 1
