# Maps sharded by region: one Deployment per shard (shard-a/, shard-b/), each with only its own
# bundles, scaled independently; an Ingress routes map-addressed HTTP (/v1/maps/{id}/...) to the
# shard holding {id}, and each shard gets its own gRPC host. Adding a region: deploy/README.md.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
bases:
  - shard-a
  - shard-b
resources:
  - ingress-http.yaml
  - ingress-grpc.yaml
