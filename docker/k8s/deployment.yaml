apiVersion: apps/v1
kind: Deployment
metadata:
  name: vitapes
  labels:
    app.kubernetes.io/name: vitapes
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: vitapes
  template:
    metadata:
      labels:
        app.kubernetes.io/name: vitapes
    spec:
      # Above VITAPES_DRAIN_S (20 s), so queued work finishes before the kubelet kills the pod.
      terminationGracePeriodSeconds: 40
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: vitapes
          image: vitapes:latest
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
          env:
            - name: VITAPES_DRAIN_S
              value: "20"
            - name: VITAPES_MAX_BATCH_SIZE
              value: "8"
            - name: VITAPES_INTRA_OP_THREADS
              value: "2"
            # Every replica shares one zero-shot gallery in PostgreSQL (secret.yaml); the pod's
            # emptyDir below only caches derived model variants.
            - name: VITAPES_GALLERY_URL
              valueFrom:
                secretKeyRef:
                  name: vitapes
                  key: VITAPES_GALLERY_URL
            - name: VITAPES_API_KEY
              valueFrom:
                secretKeyRef:
                  name: vitapes
                  key: VITAPES_API_KEY
          resources:
            requests:
              cpu: "2"
              memory: 1Gi
            limits:
              memory: 2Gi
          readinessProbe:
            httpGet:
              path: /health/ready
              port: http
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /health/live
              port: http
            initialDelaySeconds: 10
            periodSeconds: 10
            failureThreshold: 3
          startupProbe:
            httpGet:
              path: /health/ready
              port: http
            periodSeconds: 2
            failureThreshold: 60
          volumeMounts:
            - name: data
              mountPath: /data
      volumes:
        - name: data
          emptyDir: {}
