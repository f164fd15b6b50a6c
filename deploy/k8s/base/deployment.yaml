apiVersion: apps/v1
kind: Deployment
metadata:
  name: sensloc
spec:
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/component: server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # Capacity never drops during a rollout: a new pod must pass /readyz (maps loaded, one real
      # inference done) before an old one is stopped.
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/component: server
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false
      enableServiceLinks: false
      # the server's shutdown delay (shutdown_delay_s = 5 in sensloc.toml: /readyz answers 503
      # while endpoint removal reaches kube-proxy/ingress) + its drain
      # (drain_timeout_s = 30 in sensloc.toml) + 10 s margin. Keep it above their sum, or the
      # kubelet's SIGKILL cuts requests off mid-drain.
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/component: server
      containers:
        - name: sensloc
          image: sensloc
          imagePullPolicy: IfNotPresent
          args: ["serve"]
          env:
            - name: SENSLOC_CONFIG
              value: /etc/sensloc/sensloc.toml
            - name: SENSLOC_LOG_FORMAT
              value: json
            - name: RUST_LOG
              value: info
          ports:
            - name: http
              containerPort: 8080
              protocol: TCP
            - name: grpc
              containerPort: 50051
              protocol: TCP
          readinessProbe:
            # 200 only once maps are loaded and warm-up ran; 503 while loading and while draining.
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            # Cheap (no inference) and answered during start-up, so slow map loads are not killed.
            httpGet:
              path: /healthz
              port: http
            initialDelaySeconds: 10
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          resources:
            # Measured (deploy/README.md, "Memory"): VmHWM 493 MiB with the demo map at 8
            # concurrent requests (= max_in_flight), 82 MiB idle after warm-up.
            # Formula: 100 MiB + 1.2 × (bundle bytes on disk of this pod's maps)
            #          + max_in_flight × 50 MiB.  Demo: 100 + 2 + 8 × 50 = 502 MiB → request 512Mi;
            # the limit adds 50 % for allocator fragmentation and image-size spread.
            requests:
              cpu: "1"
              memory: 512Mi
            limits:
              cpu: "2"
              memory: 768Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: config
              mountPath: /etc/sensloc
              readOnly: true
            - name: api-keys
              mountPath: /etc/sensloc-keys
              readOnly: true
            - name: fusion-secret
              mountPath: /etc/sensloc-fusion
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: config
          configMap:
            name: sensloc-config
        - name: api-keys
          secret:
            secretName: sensloc-api-keys
            defaultMode: 0440
        - name: fusion-secret
          secret:
            secretName: sensloc-fusion-secret
            defaultMode: 0440
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
