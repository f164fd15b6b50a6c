# HTTP: the map id in the path picks the shard. `Prefix` matches whole path elements, so
# /v1/maps/lund covers /v1/maps/lund and /v1/maps/lund/localize but not /v1/maps/lundby.
# Un-addressed routes (/v1/localize, /v1/maps, /v1/coverage) see only one shard's maps, so they
# are not exposed here: clients pick the map id first (deploy/README.md, "Scaling model").
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: sensloc-http
  annotations:
    nginx.ingress.kubernetes.io/proxy-body-size: 20m
    nginx.ingress.kubernetes.io/proxy-read-timeout: "35"
spec:
  ingressClassName: nginx
  tls:
    - hosts: ["api.sensloc.example.com"]
      secretName: sensloc-api-tls
  rules:
    - host: api.sensloc.example.com
      http:
        paths:
          - path: /v1/maps/lund
            pathType: Prefix
            backend:
              service:
                name: shard-a-sensloc
                port:
                  name: http
          - path: /v1/maps/berlin-mitte
            pathType: Prefix
            backend:
              service:
                name: shard-b-sensloc
                port:
                  name: http
          - path: /v1/maps/berlin-kreuzberg
            pathType: Prefix
            backend:
              service:
                name: shard-b-sensloc
                port:
                  name: http
