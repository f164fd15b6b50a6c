# The key that signs and checks `fusion_state` (docs/server.md, "Sequences"): at least 16 bytes,
# the same in every replica. This placeholder is empty on purpose, so that an unconfigured
# deployment fails closed at start-up ("invalid setting `fusion_secret_file`: the secret is 0 bytes") instead of
# signing with a key per pod, which would break HTTP sequences behind the Service. Replace it, e.g.:
#   openssl rand -hex 32 > fusion-secret
#   kubectl create secret generic sensloc-fusion-secret --from-file=fusion-secret=./fusion-secret \
#     --dry-run=client -o yaml | kubectl apply -f -
# or with your secret manager under the same name and key. Rotating it invalidates the states
# that clients hold (they start a new window).
apiVersion: v1
kind: Secret
metadata:
  name: sensloc-fusion-secret
type: Opaque
stringData:
  fusion-secret: ""
