# Scale the Deployment on CPU: fits and syntheses are CPU-bound on the server's worker pool, and
# the server exports no queue or latency metric that a custom-metrics adapter could read.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: symscape
  labels:
    app.kubernetes.io/name: symscape
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: symscape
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
    scaleUp:
      stabilizationWindowSeconds: 30
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    scaleDown:
      # A new pod costs a model load; do not flap.
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
