apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: sensloc
spec:
  minReplicas: 1
  maxReplicas: 4
