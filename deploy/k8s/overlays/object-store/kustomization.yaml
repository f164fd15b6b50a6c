# Map distribution, option 1: an initContainer syncs the bundles from an object store into an
# emptyDir mounted at /maps, then a second initContainer verifies every bundle (manifest sha256s)
# with `sensloc map inspect` before the server starts. Each pod pulls its own copy: simple, no
# shared storage, start-up time grows with the map size. Option 2: ../maps-pvc.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
bases:
  - ../../base
patchesStrategicMerge:
  - deployment-maps-sync.yaml
configMapGenerator:
  - name: sensloc-maps-source
    literals:
      # rclone remote:path of this deployment's bundles (one folder per map bundle below it).
      - MAPS_SOURCE=maps:sensloc-maps/all
      # The remote `maps` is defined by env vars (RCLONE_CONFIG_MAPS_*): S3 with credentials from
      # the environment (IRSA / workload identity); swap TYPE/PROVIDER for GCS, Azure, MinIO.
      - RCLONE_CONFIG_MAPS_TYPE=s3
      - RCLONE_CONFIG_MAPS_PROVIDER=AWS
      - RCLONE_CONFIG_MAPS_ENV_AUTH=true
      - RCLONE_CONFIG_MAPS_REGION=eu-north-1
# Again here: the base's image rewrite ran before this overlay added the maps-verify initContainer.
images:
  - name: sensloc
    newName: ghcr.io/sensloc/sensloc
    newTag: 0.1.0
