#!/usr/bin/env bash
# Builds and checks the container image with podman, for machines with no Docker daemon and no
# registry (a CI runner or a container itself): the Debian 12 base comes from debootstrap and the
# Debian mirror instead of Docker Hub.
#
#   deploy/build-image.sh base              # debootstrap bookworm, import as $SYMSCAPE_BASE_IMAGE
#   deploy/build-image.sh build [TARGET]    # deploy/Dockerfile on that base (runtime|with-model)
#   deploy/build-image.sh smoke MODEL       # run the image on MODEL: SERVING, health, a synthesis
#                                           # and a fit, clean stop; then the image's HEALTHCHECK:
#                                           # healthy on the default command, failing when the
#                                           # server is not on its port
#
# `build` makes the base first when it is missing. Environment:
#   SYMSCAPE_IMAGE       the image tag (default localhost/symscape:latest)
#   SYMSCAPE_BASE_IMAGE  the local base tag (default localhost/debian:12-debootstrap)
#   DEBIAN_MIRROR        (default http://deb.debian.org/debian; security updates come from
#                        http://deb.debian.org/debian-security like in Docker Hub's debian:12)
#   PODMAN               the podman command with its global options (default "podman"; e.g.
#                        "podman --storage-driver vfs" where the overlay driver is unavailable)
#   PODMAN_RUN_ARGS      extra `podman run` options for `smoke`. Inside a container without
#                        CAP_SYS_RESOURCE the OCI runtime cannot raise rlimits: pass limits the
#                        caller already has, e.g. "--ulimit nofile=20000:20000 --ulimit
#                        nproc=4096:4096"; crun refuses a hybrid cgroup v1/v2 host, where
#                        PODMAN="podman --runtime runc" works.
#   SYMSCAPE_SMOKE_TIMEOUT_S  seconds to wait for SERVING in `smoke` (default 300)
# Needs root, podman and debootstrap (`apt-get install --no-install-recommends podman debootstrap`).
# The build stage compiles the server and client with all cores; run it under `nice` on a shared
# machine.
set -euo pipefail

# shellcheck source=deploy/common.sh
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"

IMAGE="${SYMSCAPE_IMAGE:-localhost/symscape:latest}"
BASE="${SYMSCAPE_BASE_IMAGE:-localhost/debian:12-debootstrap}"
MIRROR="${DEBIAN_MIRROR:-http://deb.debian.org/debian}"
read -r -a PODMAN <<<"${PODMAN:-podman}"
read -r -a RUN_ARGS <<<"${PODMAN_RUN_ARGS:-}"

need() {
  command -v "$1" >/dev/null 2>&1 || die "$1 is not installed (apt-get install --no-install-recommends $2)"
}

have_image() { "${PODMAN[@]}" image exists "$1"; }

make_base() {
  [ "$(id -u)" -eq 0 ] || die "debootstrap needs root"
  need debootstrap debootstrap
  local root
  root="$(mktemp -d /tmp/symscape-rootfs.XXXXXX)"
  # Removed on every exit: a half-made root must never be imported as a base.
  # shellcheck disable=SC2064  # $root is fixed now
  trap "rm -rf '$root'" EXIT
  log "debootstrap bookworm (minbase) from $MIRROR"
  debootstrap --variant=minbase bookworm "$root" "$MIRROR" >&2 ||
    die "debootstrap failed (see its log above and $root/debootstrap/debootstrap.log)"
  # The same suites as Docker Hub's debian:12: the release, its updates and security updates.
  cat >"$root/etc/apt/sources.list" <<EOF
deb $MIRROR bookworm main
deb $MIRROR bookworm-updates main
deb ${MIRROR%/debian}/debian-security bookworm-security main
EOF
  chroot "$root" apt-get clean
  rm -rf "$root"/var/lib/apt/lists/* "$root"/var/cache/apt/*.bin "$root"/debootstrap
  log "importing the root file system as $BASE"
  tar -C "$root" --numeric-owner -c . | "${PODMAN[@]}" import --change 'CMD ["bash"]' - "$BASE" >&2 ||
    die "podman import of the debootstrap root failed"
  rm -rf "$root"
  trap - EXIT
}

build_image() {
  local target="${1:-runtime}"
  case "$target" in
    runtime | with-model) ;;
    *) die "unknown target '$target' (runtime or with-model)" ;;
  esac
  need podman podman
  have_image "$BASE" || make_base
  log "building $IMAGE (target $target) from deploy/Dockerfile on $BASE"
  local t0=$SECONDS iidfile
  iidfile="$(mktemp /tmp/symscape-image-id.XXXXXX)"
  # --network host: the RUN steps reach the Debian mirror without a CNI setup. chroot isolation
  # runs the RUN steps without the namespaces an unprivileged or nested container may lack.
  # --format docker: the OCI image format has no HEALTHCHECK, and podman drops it with only a
  # warning, so an OCI image would lose the gRPC health check.
  "${PODMAN[@]}" build --format docker --isolation chroot --network host --iidfile "$iidfile" \
    --build-arg BUILD_IMAGE="$BASE" --build-arg RUNTIME_IMAGE="$BASE" \
    --ignorefile "$SYMSCAPE_ROOT/deploy/Dockerfile.dockerignore" \
    -f "$SYMSCAPE_ROOT/deploy/Dockerfile" --target "$target" -t "$IMAGE" "$SYMSCAPE_ROOT" >&2 ||
    { rm -f "$iidfile"; die "podman build failed"; }
  # podman can exit 0 when it is interrupted; the image id file is written only at the end of a
  # finished build.
  local id size
  id="$(cat "$iidfile")"
  rm -f "$iidfile"
  [ -n "$id" ] || die "podman build ended without an image (interrupted?)"
  size="$("${PODMAN[@]}" image inspect --format '{{.Size}}' "$id")" || die "cannot inspect image $id"
  log "built $IMAGE ($id) in $((SECONDS - t0)) s: $((size / 1000000)) MB"
}

# A free loopback TCP port, from the kernel.
free_port() {
  python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}

# The image's own HEALTHCHECK, run the way a container engine runs it (`podman healthcheck run`
# execs the command inside the container): on a container started with the image's default
# command, so on its real port, it must turn healthy; on one whose server listens elsewhere it
# must fail. podman without systemd does not schedule the checks itself (it logs that), so they
# are run here by hand. The containers get no network (--network none): only their own loopback,
# which is where the check connects.
healthcheck_smoke() {
  local model="$1" timeout_s="$2" hc ok=sym-hc-ok-$$ bad=sym-hc-bad-$$ t0 status
  hc="$("${PODMAN[@]}" image inspect --format '{{json .Config.Healthcheck}}' "$IMAGE")" ||
    die "cannot inspect $IMAGE"
  grep -q '"health"' <<<"$hc" ||
    die "$IMAGE has no HEALTHCHECK (config: $hc); an OCI-format build drops it, build with --format docker"
  log "image HEALTHCHECK: $hc"
  # shellcheck disable=SC2064  # the names are fixed now
  trap "'${PODMAN[0]}' ${PODMAN[*]:1} rm -f '$ok' '$bad' >/dev/null 2>&1 || true" EXIT
  "${PODMAN[@]}" run -d --name "$ok" --network none "${RUN_ARGS[@]}" \
    -v "$(readlink -f "$model")":/models/default.ssm:ro "$IMAGE" >/dev/null ||
    die "podman run (default command) failed"
  t0=$SECONDS
  until "${PODMAN[@]}" healthcheck run "$ok" >/dev/null 2>&1; do
    if [ "$("${PODMAN[@]}" inspect --format '{{.State.Running}}' "$ok" 2>/dev/null)" != true ]; then
      "${PODMAN[@]}" logs "$ok" >&2 || true
      die "the container with the default command stopped before its health check passed"
    fi
    [ $((SECONDS - t0)) -lt "$timeout_s" ] || die "the HEALTHCHECK did not pass within $timeout_s s"
    sleep 1
  done
  status="$("${PODMAN[@]}" inspect --format '{{.State.Health.Status}}' "$ok")"
  [ "$status" = healthy ] || die "the HEALTHCHECK passed but the container's health is '$status'"
  log "HEALTHCHECK: healthy $((SECONDS - t0)) s after start (default command, model mounted)"
  # The check must be able to fail: a server on another port than the one it probes.
  "${PODMAN[@]}" run -d --name "$bad" --network none "${RUN_ARGS[@]}" \
    -v "$(readlink -f "$model")":/models/default.ssm:ro "$IMAGE" \
    --model /models/default.ssm --listen 127.0.0.1:50052 >/dev/null || die "podman run (port 50052) failed"
  t0=$SECONDS
  until grep -Eq 'SERVING [0-9.]+ ms after start' <("${PODMAN[@]}" logs "$bad" 2>&1); do
    [ "$("${PODMAN[@]}" inspect --format '{{.State.Running}}' "$bad" 2>/dev/null)" = true ] ||
      die "the container on port 50052 stopped"
    [ $((SECONDS - t0)) -lt "$timeout_s" ] || die "the server on port 50052 logged no SERVING in $timeout_s s"
    sleep 1
  done
  if "${PODMAN[@]}" healthcheck run "$bad" >/dev/null 2>&1; then
    die "the HEALTHCHECK passed on a container whose server does not listen on 50051"
  fi
  status="$("${PODMAN[@]}" inspect --format '{{.State.Health.Status}}' "$bad")"
  [ "$status" != healthy ] || die "a failed HEALTHCHECK left the container healthy"
  log "HEALTHCHECK: fails on a server listening on another port (health '$status': in its start period)"
  "${PODMAN[@]}" rm -f "$ok" "$bad" >/dev/null 2>&1 || true
  trap - EXIT
}

smoke() {
  local model="${1:-}"
  [ -n "$model" ] || die "usage: $0 smoke MODEL.ssm"
  [ -f "$model" ] || die "model file $model does not exist"
  need podman podman
  have_image "$IMAGE" || die "image $IMAGE is not built (run: $0 build)"
  local port name timeout_s="${SYMSCAPE_SMOKE_TIMEOUT_S:-300}" t0
  port="$(free_port)"
  name="symscape-smoke-$$"
  # Host networking (no CNI needed); the image's own user, entrypoint and model path.
  "${PODMAN[@]}" run -d --name "$name" --network host "${RUN_ARGS[@]}" \
    -v "$(readlink -f "$model")":/models/default.ssm:ro \
    "$IMAGE" --model /models/default.ssm --listen "127.0.0.1:$port" >/dev/null ||
    die "podman run failed"
  # shellcheck disable=SC2064  # $name is fixed now
  trap "'${PODMAN[0]}' ${PODMAN[*]:1} rm -f '$name' >/dev/null 2>&1 || true" EXIT
  t0=$SECONDS
  log "container $name on port $port, model $model; waiting for SERVING"
  # The image's HEALTHCHECK command, run inside the container.
  until "${PODMAN[@]}" exec "$name" /usr/local/bin/symscape-client --server "127.0.0.1:$port" \
    health --timeout 3 >/dev/null 2>&1; do
    if [ "$("${PODMAN[@]}" inspect --format '{{.State.Running}}' "$name" 2>/dev/null)" != true ]; then
      "${PODMAN[@]}" logs "$name" >&2 || true
      die "the container stopped before SERVING"
    fi
    [ $((SECONDS - t0)) -lt "$timeout_s" ] || die "not SERVING after $timeout_s s"
    sleep 1
  done
  log "SERVING after $((SECONDS - t0)) s; user $("${PODMAN[@]}" exec "$name" id -u)"
  "${PODMAN[@]}" exec "$name" /usr/local/bin/symscape-client --server "127.0.0.1:$port" health >&2
  # Real work through the image's own client: syntheses and fits of a scan sampled from the
  # model (bench synthesizes the body, samples it and fits it), every answer checked.
  # One short bench per method: a closed-loop bench always completes its first request, while
  # one mixed bench on a busy machine may spend its whole duration on a single fit.
  local out op
  for op in synth fit; do
    out="$("${PODMAN[@]}" exec "$name" /usr/local/bin/symscape-client --server "127.0.0.1:$port" \
      bench --duration 1 --concurrency 1 --mix "$op=1" --fit-points 5000 --timeout 300 2>&1)" ||
      die "bench ($op) inside the container failed: $out"
    printf '%s\n' "$out" >&2
    grep -q "errors: none" <<<"$out" || die "bench ($op) inside the container had errors"
    grep -Eq "$op +[1-9][0-9]* requests" <<<"$out" || die "no $op request completed inside the container"
  done
  # And from outside the container, with the host's client when one is built.
  if [ -x "$SYMSCAPE_BIN/symscape-client" ]; then
    "$SYMSCAPE_BIN/symscape-client" --server "127.0.0.1:$port" info >&2 ||
      die "the host's client cannot reach the container's server"
  fi
  log "stopping (SIGTERM)"
  t0=$SECONDS
  "${PODMAN[@]}" stop --time 30 "$name" >/dev/null
  local rc
  rc="$("${PODMAN[@]}" inspect --format '{{.State.ExitCode}}' "$name")"
  [ "$rc" = 0 ] || {
    "${PODMAN[@]}" logs "$name" >&2 || true
    die "the server exited with $rc after SIGTERM"
  }
  log "server exited 0 after SIGTERM in $((SECONDS - t0)) s"
  "${PODMAN[@]}" rm -f "$name" >/dev/null 2>&1 || true
  trap - EXIT
  healthcheck_smoke "$model" "$timeout_s"
  log "smoke test passed"
}

case "${1:-}" in
  base) need podman podman && make_base ;;
  build) build_image "${2:-runtime}" ;;
  smoke) smoke "${2:-}" ;;
  *) die "usage: $0 base | build [runtime|with-model] | smoke MODEL.ssm" ;;
esac
