# symscape-server replicas. Each pod loads the model once at start and is stateless after that
# (apart from open Animate streams), so the Deployment scales by replicas (hpa.yaml).
#
# Image: deploy/Dockerfile --target with-model (the model built in at /models/default.ssm); push
# it to your registry and set `image` below. For the model-less image, mount the .ssm file at
# /models/default.ssm instead (a read-only volume; see the commented volume below).
#
# Memory (measured, README "Running in production"): on the default model (13,380 vertices,
# 300 + 50 components, a 358 MB .ssm) with 2 workers, VmRSS is 532 MiB idle, VmHWM 650 MiB
# under mixed fit/animate/synthesize load and 808 MiB with four clients sending 200,000-point
# fits (the server's --max-points). The request covers that peak; the limit leaves headroom.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: symscape
  labels:
    app.kubernetes.io/name: symscape
spec:
  replicas: 2
  revisionHistoryLimit: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: symscape
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: symscape
    spec:
      # SIGTERM drain: preStop sleep 5 s (endpoints and DNS drop the pod first), then the server
      # answers NOT_SERVING, keeps serving for --drain-s 1 s while health-checking clients move
      # away, refuses new calls and gives in-flight ones --grace-s 10 s. 30 s leaves room above
      # 5 + 1 + 10 before the kubelet's SIGKILL.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: server
          image: symscape:with-model
          imagePullPolicy: IfNotPresent
          # --workers matches the CPU request: without it the pool is sized from the node's CPUs.
          args: ["--model", "/models/default.ssm", "--listen", "0.0.0.0:50051",
                 "--workers", "2", "--queue", "8", "--drain-s", "1", "--grace-s", "10"]
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
          # Native gRPC probes (Kubernetes >= 1.27 GA) against grpc.health.v1. The server
          # reports SERVING only after the model has loaded; allow 2 minutes for that.
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 60
          readinessProbe:
            grpc:
              port: 50051
              service: symscape.v1.BodyModelService
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 1
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          lifecycle:
            preStop:
              exec:
                command: ["sleep", "5"]
          resources:
            requests:
              cpu: "2"
              memory: 1Gi
            limits:
              memory: 1536Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
      #     volumeMounts:                # model-less image: mount the model instead
      #       - name: model
      #         mountPath: /models
      #         readOnly: true
      # volumes:
      #   - name: model
      #     persistentVolumeClaim:
      #       claimName: symscape-models  # holding default.ssm
      #       readOnly: true
