# The shared gallery's database and the keys for POST/DELETE /references. Replace the values (or
# create it with `kubectl create secret generic vitapes --from-literal=VITAPES_GALLERY_URL=...
# --from-literal=VITAPES_API_KEY=... --from-literal=VITAPES_API_KEYS=`); the Deployments read all
# three from it. VITAPES_API_KEYS holds more accepted keys, comma-separated, while a key is rotated
# (docs/deploy.md, "API keys and secrets"); empty, it adds none.
apiVersion: v1
kind: Secret
metadata:
  name: vitapes
  labels:
    app.kubernetes.io/name: vitapes
type: Opaque
stringData:
  VITAPES_GALLERY_URL: postgresql://vitapes:change-me@postgres.default.svc:5432/vitapes
  VITAPES_API_KEY: change-me
  VITAPES_API_KEYS: ""
