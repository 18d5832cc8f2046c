# Headless Service: no virtual IP, one DNS A record per ready symscape pod. gRPC clients resolve
# it and balance requests themselves (symscape-client --server dns:///symscape-headless:50051
# uses round_robin with health checking); Envoy (envoy.yaml) resolves it the same way.
# A ClusterIP Service would hand each client one long-lived HTTP/2 connection to one pod.
apiVersion: v1
kind: Service
metadata:
  name: symscape-headless
  labels:
    app.kubernetes.io/name: symscape
spec:
  clusterIP: None
  # Only ready pods: a pod that is starting (loading the model) or draining is not in DNS.
  publishNotReadyAddresses: false
  selector:
    app.kubernetes.io/name: symscape
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
