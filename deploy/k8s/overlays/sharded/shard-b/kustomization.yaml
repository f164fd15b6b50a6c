# Shard b: its own Deployment, Service, HPA and PDB (prefix shard-b-), serving only the bundles
# below maps:sensloc-maps/shards/b: berlin-mitte, berlin-kreuzberg (example ids). Sized for those maps (deploy/README.md, "Memory").
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
bases:
  - ../../object-store
namePrefix: shard-b-
commonLabels:
  sensloc.io/shard: "b"
configMapGenerator:
  - name: sensloc-maps-source
    behavior: merge
    literals:
      - MAPS_SOURCE=maps:sensloc-maps/shards/b
patchesStrategicMerge:
  - resources.yaml
