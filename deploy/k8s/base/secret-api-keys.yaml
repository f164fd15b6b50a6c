# API keys, one `NAME KEY` per line (KEY: 16–512 visible ASCII characters). This placeholder has
# no key on purpose, so an unconfigured deployment fails closed at start-up ("API keys file ...
# has no key") instead of serving without authentication or with a key published in git.
# Replace it, e.g.:
#   kubectl create secret generic sensloc-api-keys --from-file=api-keys=./keys.txt \
#     --dry-run=client -o yaml | kubectl apply -f -
# or with your secret manager (External Secrets, Sealed Secrets) under the same name and key.
apiVersion: v1
kind: Secret
metadata:
  name: sensloc-api-keys
type: Opaque
stringData:
  api-keys: |
    # NAME KEY  (replace this file's content; see the comment above)
