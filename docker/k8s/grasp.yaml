# The grasp model: the same image as deployment.yaml, another VITAPES_MODEL_DIR. Its pairs carry a
# camera frame and both gripper jaws' GelSight frames (`tactile`, `tactile_b`). It shares the Secret
# (and so the PostgreSQL gallery, where galleries are keyed by model) with the material model.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: vitapes-grasp
  labels:
    app.kubernetes.io/name: vitapes-grasp
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: vitapes-grasp
  template:
    metadata:
      labels:
        app.kubernetes.io/name: vitapes-grasp
    spec:
      terminationGracePeriodSeconds: 40
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
      - name: vitapes
        image: vitapes:latest
        imagePullPolicy: IfNotPresent
        # Locked down: nothing but the data dir and /tmp (emptyDirs below) is writable.
        securityContext:
          allowPrivilegeEscalation: false
          readOnlyRootFilesystem: true
          capabilities:
            drop: [ALL]
        ports:
        - name: http
          containerPort: 8000
        env:
        - name: VITAPES_MODEL_DIR
          value: /app/models/vitapes-grasp-synth
        - name: VITAPES_DRAIN_S
          value: '20'
        - name: VITAPES_MAX_BATCH_SIZE
          value: '8'
        - name: VITAPES_INTRA_OP_THREADS
          value: '2'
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
        - name: VITAPES_API_KEYS
          valueFrom:
            secretKeyRef:
              name: vitapes
              key: VITAPES_API_KEYS
        - name: VITAPES_BODY_TIMEOUT_S
          value: '30'
        - name: VITAPES_KEEP_ALIVE_S
          value: '5'
        - name: VITAPES_MAX_CONNECTIONS
          value: '1024'
        resources:
          requests:
            cpu: '2'
            memory: 1Gi
          limits:
            memory: 2Gi
        readinessProbe:
          httpGet:
            path: /health/ready
            port: http
          periodSeconds: 5
          timeoutSeconds: 2
          failureThreshold: 2
        livenessProbe:
          httpGet:
            path: /health/live
            port: http
          initialDelaySeconds: 10
          periodSeconds: 10
          timeoutSeconds: 2
          failureThreshold: 3
        startupProbe:
          httpGet:
            path: /health/ready
            port: http
          periodSeconds: 2
          timeoutSeconds: 2
          failureThreshold: 60
        volumeMounts:
        - name: data
          mountPath: /data
        - name: tmp
          mountPath: /tmp
      volumes:
      - name: data
        emptyDir: {}
      - name: tmp
        emptyDir:
          medium: Memory
          sizeLimit: 64Mi
---
apiVersion: v1
kind: Service
metadata:
  name: vitapes-grasp
  labels:
    app.kubernetes.io/name: vitapes-grasp
spec:
  selector:
    app.kubernetes.io/name: vitapes-grasp
  ports:
  - name: http
    port: 80
    targetPort: http
