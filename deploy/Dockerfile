# syntax=docker/dockerfile:1
# symscape-server image: a Debian 12 build stage and a slim runtime stage with only the shared
# libraries the binaries link (checked against `ldd` by deploy/check-deploy.sh), run as a
# non-root user. Build from the repository root (BuildKit, the default builder since Docker 23,
# reads deploy/Dockerfile.dockerignore):
#
#   docker build -f deploy/Dockerfile -t symscape .                   # model mounted at run time
#   docker run --rm -p 50051:50051 -v "$MODEL":/models/default.ssm:ro symscape
#
#   cp "$MODEL" models/default.ssm                                     # or: model built in
#   docker build -f deploy/Dockerfile --target with-model -t symscape:with-model .
#
# MODEL is a trained .ssm file, e.g. the default model: MODEL="$(./deploy/model-path.sh)".
#
# BUILD_IMAGE and RUNTIME_IMAGE name the two Debian 12 bases, for registries other than Docker
# Hub or a local base image (deploy/build-image.sh makes one with debootstrap and builds with
# podman where no Docker daemon or registry is reachable):
#   --build-arg BUILD_IMAGE=localhost/debian:12 --build-arg RUNTIME_IMAGE=localhost/debian:12
ARG BUILD_IMAGE=debian:12
ARG RUNTIME_IMAGE=debian:12-slim

# ---- build -----------------------------------------------------------------------------------
FROM ${BUILD_IMAGE} AS builder
ARG DEBIAN_FRONTEND=noninteractive
# What the build needs from deploy/setup.sh's packages (not GoogleTest, git, npm, PyYAML).
# builder-packages:begin
RUN apt-get update && apt-get install -y --no-install-recommends \
      build-essential cmake pkg-config \
      libeigen3-dev libceres-dev libsuitesparse-dev libabsl-dev \
      libgrpc++-dev protobuf-compiler-grpc libprotobuf-dev protobuf-compiler \
      libpcl-dev libspdlog-dev nlohmann-json3-dev libcli11-dev \
      zlib1g-dev \
    && rm -rf /var/lib/apt/lists/*
# builder-packages:end
WORKDIR /src
COPY CMakeLists.txt ./
COPY proto proto
COPY model model
COPY server server
COPY client client
RUN cmake -S . -B build -DCMAKE_BUILD_TYPE=Release -DSYMSCAPE_BUILD_TESTS=OFF \
    && cmake --build build -j"$(nproc)" --target symscape-server symscape-client \
    && strip build/bin/symscape-server build/bin/symscape-client

# ---- runtime ---------------------------------------------------------------------------------
FROM ${RUNTIME_IMAGE} AS runtime-base
ARG DEBIAN_FRONTEND=noninteractive
# The Debian packages that own the libraries symscape-server and symscape-client link directly
# (apt brings their own dependencies). deploy/check-deploy.sh compares this list with ldd.
# runtime-packages:begin
RUN apt-get update && apt-get install -y --no-install-recommends \
      libc6 libgcc-s1 libstdc++6 zlib1g liblz4-1 libssl3 \
      libabsl20220623 libprotobuf32 libgrpc29 libgrpc++1.51 \
      libspdlog1.10 libfmt9 libgoogle-glog0v6 \
      libcholmod3 libcxsparse3 libatlas3-base \
      libpcl-common1.13 libpcl-io1.13 \
    && rm -rf /var/lib/apt/lists/*
# runtime-packages:end
RUN groupadd --system --gid 10001 symscape \
    && useradd --system --uid 10001 --gid symscape --home-dir /nonexistent --no-create-home \
         --shell /usr/sbin/nologin symscape \
    && mkdir -p /models
COPY --from=builder /src/build/bin/symscape-server /src/build/bin/symscape-client /usr/local/bin/
USER 10001:10001
EXPOSE 50051
# The server drains on SIGTERM (NOT_SERVING, --drain-s of serving, then in-flight calls get
# --grace-s seconds, exit 0).
STOPSIGNAL SIGTERM
# Exit 0 only when the server and the symscape.v1.BodyModelService health status are SERVING.
HEALTHCHECK --interval=10s --timeout=5s --start-period=120s --retries=3 \
  CMD ["/usr/local/bin/symscape-client", "--server", "127.0.0.1:50051", "health", "--timeout", "3"]
ENTRYPOINT ["/usr/local/bin/symscape-server"]
CMD ["--model", "/models/default.ssm", "--listen", "0.0.0.0:50051"]

# ---- runtime with the model file in the image (--target with-model) --------------------------
FROM runtime-base AS with-model
# A path inside the build context (the repository root).
ARG MODEL_FILE=models/default.ssm
COPY --chmod=0444 ${MODEL_FILE} /models/default.ssm

# ---- runtime, model mounted at /models/default.ssm (the default target) ----------------------
FROM runtime-base AS runtime
