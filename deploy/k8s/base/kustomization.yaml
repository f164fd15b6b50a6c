# sensloc base: one stateless Deployment serving every map bundle below /maps (here the demo map
# baked into the image). Overlays: ../overlays/{gpu,object-store,maps-pvc,sharded}.
# Kept to the kustomize v2.0.3 syntax that Debian's kubectl 1.20 understands, so CI can render it
# with Debian's kubernetes-client as well as with a current kubectl (scripts/validate_deploy.sh).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
commonLabels:
  app.kubernetes.io/name: sensloc
  app.kubernetes.io/part-of: sensloc
resources:
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
  - secret-api-keys.yaml
  - secret-fusion.yaml
configMapGenerator:
  # The content hash in the generated name rolls the Deployment on every config change.
  - name: sensloc-config
    files:
      - sensloc.toml
images:
  - name: sensloc
    newName: ghcr.io/sensloc/sensloc
    newTag: 0.1.0
