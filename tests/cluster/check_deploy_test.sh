#!/usr/bin/env bash
# deploy/check-deploy.sh must catch what it claims to check. Each case copies deploy/k8s to a
# temp dir, damages one thing (a wrong port, a selector that matches nothing, an Envoy filter
# chain Envoy would refuse, ...) and expects the check to fail with a message naming it; the
# undamaged copy must pass. Needs python3 with PyYAML (exit 77, ctest: skipped, without it).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
say() { printf '[check_deploy_test] %s\n' "$*" >&2; }
fail() {
  say "FAIL: $*"
  exit 1
}
python3 -c 'import yaml' >/dev/null 2>&1 || {
  say "SKIP: python3 with PyYAML is not installed"
  exit 77
}

# The interpreter itself first on PATH: a version manager's python3 shim costs about a second
# per start, and this test starts python3 some fifty times.
PATH="$(dirname "$(python3 -c 'import sys; print(sys.executable)')"):$PATH"

WORK="$(mktemp -d /tmp/symscape-check-deploy-test.XXXXXX)"
trap 'rm -rf "$WORK"' EXIT

# check DIR: runs the manifest checks on DIR; prints their output, returns their status.
check() {
  SYMSCAPE_K8S_DIR="$1" SYMSCAPE_DEPLOY_CHECKS=manifests bash "$ROOT/deploy/check-deploy.sh" 2>&1
}

# damaged NAME FILE PYTHON EXPECTED: a copy of deploy/k8s where PYTHON (statements on `docs`,
# the parsed documents of FILE) changed FILE; the check must fail and print EXPECTED.
cases=0
damaged() {
  local name="$1" file="$2" code="$3" expected="$4" dir="$WORK/$1" out rc=0
  cp -r "$ROOT/deploy/k8s" "$dir"
  python3 - "$dir/$file" "$code" <<'PY'
import sys, yaml
path, code = sys.argv[1], sys.argv[2]
with open(path) as f:
    docs = [d for d in yaml.safe_load_all(f) if d is not None]
exec(code)
with open(path, "w") as f:
    yaml.safe_dump_all(docs, f, sort_keys=False)
PY
  out="$(check "$dir")" || rc=$?
  [ "$rc" -ne 0 ] || fail "$name: check-deploy.sh passed a damaged $file"
  grep -qF -- "$expected" <<<"$out" || {
    printf '%s\n' "$out" >&2
    fail "$name: check-deploy.sh failed but did not say '$expected'"
  }
  cases=$((cases + 1))
}

# The untouched manifests, re-serialised the same way as the damaged ones, pass.
cp -r "$ROOT/deploy/k8s" "$WORK/clean"
out="$(check "$WORK/clean")" || { printf '%s\n' "$out" >&2; fail "check-deploy.sh fails on deploy/k8s itself"; }

d0='docs[0]["spec"]["template"]["spec"]'
damaged probe-port deployment.yaml \
  "c = ${d0}['containers'][0]; c['readinessProbe']['grpc']['port'] = 50052" \
  "readinessProbe: port 50052 is not the gRPC port"
damaged http-probe deployment.yaml \
  "c = ${d0}['containers'][0]; c['livenessProbe'] = {'httpGet': {'port': 8080, 'path': '/'}}" \
  "livenessProbe: not a native grpc probe"
damaged selector deployment.yaml \
  "docs[0]['spec']['selector']['matchLabels'] = {'app': 'other'}" \
  "Deployment selector does not match its pod labels"
damaged short-grace deployment.yaml \
  "${d0}['terminationGracePeriodSeconds'] = 5" \
  "terminationGracePeriodSeconds 5"
damaged root-user deployment.yaml \
  "${d0}['securityContext'].pop('runAsNonRoot', None)" \
  "the pod does not require a non-root user"
damaged not-headless service.yaml \
  "docs[0]['spec'].pop('clusterIP', None)" \
  "symscape-headless is not headless"
damaged hpa-target hpa.yaml \
  "docs[0]['spec']['scaleTargetRef']['name'] = 'other'" \
  "the HPA does not scale the symscape Deployment"
damaged envoy-http1 envoy.yaml \
  "docs[0]['static_resources']['clusters'][0].pop('typed_extension_protocol_options')" \
  "upstream is not HTTP/2"
damaged envoy-no-health envoy.yaml \
  "docs[0]['static_resources']['clusters'][0].pop('health_checks')" \
  "no gRPC health check"
damaged envoy-route envoy.yaml \
  "f = docs[0]['static_resources']['listeners'][0]['filter_chains'][0]['filters'][0]
f['typed_config']['route_config']['virtual_hosts'][0]['routes'][0]['route']['cluster'] = 'nowhere'" \
  "envoy route to unknown cluster nowhere"
damaged envoy-router-last envoy.yaml \
  "f = docs[0]['static_resources']['listeners'][0]['filter_chains'][0]['filters'][0]
f['typed_config']['http_filters'].append({'name': 'envoy.filters.http.cors'})" \
  "the last HTTP filter is not the router"
damaged envoy-untyped envoy.yaml \
  "f = docs[0]['static_resources']['listeners'][0]['filter_chains'][0]['filters'][0]
f['typed_config']['http_filters'][0]['typed_config'].pop('@type')" \
  "without an envoy '@type'"
damaged envoy-port envoy.yaml \
  "docs[0]['static_resources']['listeners'][0]['address']['socket_address']['port_value'] = 9090" \
  "are not the envoy listener ports [9090]"
damaged envoy-config-path envoy-deployment.yaml \
  "docs[0]['spec']['template']['spec']['containers'][0]['args'][1] = '/etc/other/envoy.yaml'" \
  "is not envoy.yaml in a mounted ConfigMap"
damaged envoy-service envoy-deployment.yaml \
  "docs[1]['spec']['selector'] = {'app': 'other'}" \
  "the symscape Service selects other pods than symscape-envoy's"
damaged unlisted kustomization.yaml \
  "docs[0]['resources'].remove('pdb.yaml')" \
  "kustomization.yaml does not list pdb.yaml"
say "PASS: deploy/k8s passes; $cases damaged copies fail with the expected message"
