# Envoy in front of the symscape pods, for clients that cannot balance requests themselves:
# they connect to the ClusterIP Service "symscape" (port 8080) and Envoy spreads every request
# over the ready pods behind symscape-headless (config: envoy.yaml, as a generated ConfigMap).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: symscape-envoy
  labels:
    app.kubernetes.io/name: symscape-envoy
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: symscape-envoy
  template:
    metadata:
      labels:
        app.kubernetes.io/name: symscape-envoy
    spec:
      containers:
        - name: envoy
          image: envoyproxy/envoy:v1.31-latest
          args: ["-c", "/etc/envoy/envoy.yaml", "--log-level", "warn"]
          ports:
            - name: grpc
              containerPort: 8080
          readinessProbe:
            tcpSocket:
              port: grpc
            periodSeconds: 5
          resources:
            requests:
              cpu: 250m
              memory: 128Mi
            limits:
              memory: 512Mi
          volumeMounts:
            - name: config
              mountPath: /etc/envoy
              readOnly: true
      volumes:
        - name: config
          configMap:
            name: symscape-envoy
---
apiVersion: v1
kind: Service
metadata:
  name: symscape
  labels:
    app.kubernetes.io/name: symscape-envoy
spec:
  selector:
    app.kubernetes.io/name: symscape-envoy
  ports:
    - name: grpc
      port: 8080
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
