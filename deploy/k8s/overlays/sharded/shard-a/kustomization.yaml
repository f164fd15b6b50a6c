# Shard a: its own Deployment, Service, HPA and PDB (prefix shard-a-), serving only the bundles
# below maps:sensloc-maps/shards/a: lund (the demo map). Sized for those maps (deploy/README.md, "Memory").
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
bases:
  - ../../object-store
namePrefix: shard-a-
commonLabels:
  sensloc.io/shard: "a"
configMapGenerator:
  - name: sensloc-maps-source
    behavior: merge
    literals:
      - MAPS_SOURCE=maps:sensloc-maps/shards/a
