apiVersion: apps/v1
kind: Deployment
metadata:
  name: sensloc
spec:
  template:
    spec:
      initContainers:
        - name: maps-sync
          image: rclone/rclone:1.68.2
          # --checksum: compare by hash, not mtime; the bucket layout is <id>/<files of the bundle>.
          args:
            - copy
            - --checksum
            - --transfers=8
            - --cache-dir=/tmp/rclone
            - $(MAPS_SOURCE)
            - /maps
          envFrom:
            - configMapRef:
                name: sensloc-maps-source
          env:
            - name: HOME
              value: /tmp
          resources:
            requests:
              cpu: 250m
              memory: 128Mi
            limits:
              cpu: "1"
              memory: 256Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            runAsUser: 10001
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: maps
              mountPath: /maps
            - name: tmp
              mountPath: /tmp
        - name: maps-verify
          # The server image itself: every bundle's files against its manifest's sha256s. A
          # truncated or tampered download fails the pod here, with the bundle named, instead of
          # in the server's start-up (which checks again).
          image: sensloc
          command: ["/bin/sh", "-c"]
          args:
            - |
              set -eu
              n=0
              for m in $(find /maps -name manifest.json); do
                /opt/sensloc/sensloc map inspect "$(dirname "$m")" >/dev/null
                n=$((n + 1))
              done
              [ "$n" -gt 0 ] || { echo "no map bundle (manifest.json) below /maps after sync" >&2; exit 1; }
              echo "verified $n map bundle(s)"
          # `map inspect` holds one bundle at a time: measured max RSS 104 MiB for a 94 MiB bundle,
          # 9 MiB for the demo map, so the limit must be ≥ 1.2 × the largest bundle + 20 MiB.
          resources:
            requests:
              cpu: 250m
              memory: 128Mi
            limits:
              cpu: "1"
              memory: 512Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: maps
              mountPath: /maps
              readOnly: true
            - name: tmp
              mountPath: /tmp
      containers:
        - name: sensloc
          volumeMounts:
            - name: maps
              mountPath: /maps
              readOnly: true
      volumes:
        - name: maps
          emptyDir:
            # Sum of this pod's bundles plus headroom; counts toward the pod's ephemeral storage.
            sizeLimit: 2Gi
