# Localization is CPU-bound (feature network + matching + RANSAC): CPU tracks load, and the
# admission cap (max_in_flight) turns overload into fast 429s rather than queueing, so scale out
# before the cap is reached.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: sensloc
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: sensloc
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          # Of the 1-CPU request.
          averageUtilization: 60
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Percent
          value: 100
          periodSeconds: 30
    scaleDown:
      # New pods need maps loaded + warm-up before they serve: do not flap.
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 60
