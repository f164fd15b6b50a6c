# gRPC: one host per shard (the map id travels inside the protobuf message, which an ingress
# cannot route on). ingress-nginx speaks HTTP/2 to the backend with backend-protocol GRPC, and
# needs TLS on the client side for gRPC.
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: sensloc-grpc
  annotations:
    nginx.ingress.kubernetes.io/backend-protocol: GRPC
    nginx.ingress.kubernetes.io/proxy-body-size: 20m
spec:
  ingressClassName: nginx
  tls:
    - hosts: ["a.grpc.sensloc.example.com", "b.grpc.sensloc.example.com"]
      secretName: sensloc-grpc-tls
  rules:
    - host: a.grpc.sensloc.example.com
      http:
        paths:
          - path: /
            pathType: Prefix
            backend:
              service:
                name: shard-a-sensloc
                port:
                  name: grpc
    - host: b.grpc.sensloc.example.com
      http:
        paths:
          - path: /
            pathType: Prefix
            backend:
              service:
                name: shard-b-sensloc
                port:
                  name: grpc
