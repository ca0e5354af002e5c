# Scale on CPU: on CPU nodes the engine saturates the cores it is given.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: vitapes
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: vitapes
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 120
