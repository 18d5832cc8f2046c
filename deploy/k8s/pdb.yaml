# Voluntary disruptions (node drains, cluster upgrades) take down at most one symscape pod at a
# time; each one drains its in-flight calls on SIGTERM before it goes.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: symscape
  labels:
    app.kubernetes.io/name: symscape
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: symscape
