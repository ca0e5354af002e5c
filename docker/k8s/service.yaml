apiVersion: v1
kind: Service
metadata:
  name: vitapes
  labels:
    app.kubernetes.io/name: vitapes
spec:
  selector:
    app.kubernetes.io/name: vitapes
  ports:
    - name: http
      port: 80
      targetPort: http
    - name: grpc
      port: 8001
      targetPort: grpc
