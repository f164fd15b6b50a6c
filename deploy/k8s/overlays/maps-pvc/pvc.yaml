apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  # Versioned name: a new map release is a new claim (see deploy/README.md, "New map version").
  name: sensloc-maps-v1
spec:
  accessModes: ["ReadOnlyMany"]
  storageClassName: sensloc-maps-rox
  resources:
    requests:
      storage: 10Gi
