# Shard b holds larger maps than the demo: memory = 100 MiB + 1.2 × bundle bytes + 8 × 50 MiB.
# Example for 2 bundles of 1 GiB on disk: 100 + 2458 + 400 ≈ 3 GiB request.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: sensloc
spec:
  template:
    spec:
      containers:
        - name: sensloc
          resources:
            requests:
              memory: 3Gi
            limits:
              memory: 4Gi
      volumes:
        - name: maps
          emptyDir:
            sizeLimit: 4Gi
      initContainers:
        - name: maps-verify
          # ≥ 1.2 × the largest bundle (1 GiB) + 20 MiB; init containers do not add to the pod's
          # request beyond the server's own.
          resources:
            limits:
              memory: 1536Mi
