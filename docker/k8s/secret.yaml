# The shared gallery's database and the key for POST/DELETE /references. Replace the values (or
# create it with `kubectl create secret generic vitapes --from-literal=VITAPES_GALLERY_URL=...
# --from-literal=VITAPES_API_KEY=...`); the Deployment reads both keys from it.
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
