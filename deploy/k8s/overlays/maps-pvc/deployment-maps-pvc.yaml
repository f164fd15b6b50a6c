apiVersion: apps/v1
kind: Deployment
metadata:
  name: sensloc
spec:
  template:
    spec:
      containers:
        - name: sensloc
          volumeMounts:
            - name: maps
              mountPath: /maps
              readOnly: true
      volumes:
        - name: maps
          persistentVolumeClaim:
            claimName: sensloc-maps-v1
            readOnly: true
