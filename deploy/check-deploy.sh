#!/usr/bin/env bash
# Checks what can be checked of the container and the manifests on a machine without Docker or
# a Kubernetes cluster:
#   1. the Dockerfile's runtime package list is exactly the Debian packages that own the shared
#      libraries symscape-server and symscape-client link directly (their NEEDED entries,
#      resolved with ldd, owners from dpkg);
#   2. the Dockerfile's build packages are all in deploy/setup.sh's list;
#   3. deploy/k8s/*.yaml parse, and agree with each other and with the server: probes and
#      Services on the container's gRPC port, selectors matching the pod labels, the grace
#      period above preStop + the server's --drain-s + --grace-s, an HTTP/2 upstream with gRPC health
#      checks in envoy.yaml, every file listed in kustomization.yaml (needs python3 with PyYAML;
#      reported as not checked without it), and kubectl kustomize builds them (when kubectl is
#      installed; no cluster needed).
# Exit 0 when everything checked holds, 1 otherwise. SYMSCAPE_BIN_DIR: the built executables;
# SYMSCAPE_K8S_DIR: the manifest folder (default deploy/k8s); SYMSCAPE_DEPLOY_CHECKS=manifests
# runs only the checks of 3.
set -euo pipefail

# shellcheck source=deploy/common.sh
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"

BIN_DIR="${SYMSCAPE_BIN_DIR:-$SYMSCAPE_BIN}"
DOCKERFILE="$SYMSCAPE_ROOT/deploy/Dockerfile"
# SYMSCAPE_K8S_DIR: the manifests to check (default deploy/k8s; tests check damaged copies).
K8S="${SYMSCAPE_K8S_DIR:-$SYMSCAPE_ROOT/deploy/k8s}"
failures=0
problem() {
  log "FAIL: $*"
  failures=$((failures + 1))
}

# Package names between "# NAME:begin" and "# NAME:end" in the Dockerfile, one per line, sorted.
dockerfile_packages() {
  sed -n "/^# $1:begin/,/^# $1:end/p" "$DOCKERFILE" |
    sed -e 's/#.*//' -e 's/\\$//' |
    tr ' ' '\n' |
    { grep -E '^[a-z0-9][a-z0-9.+-]+$' || true; } |
    { grep -vxE 'apt-get|update|install|rm' || true; } |
    sort -u
}

# The paths under which dpkg may have recorded library file $1 (Debian 12 merges /lib into
# /usr/lib, and packages record either; the file may be a symlink), one per line.
candidate_paths() {
  local path="$1" real
  real="$(readlink -f "$path")"
  printf '%s\n' "$path" "/usr${path#/usr}" "${path#/usr}" "$real" "/usr${real#/usr}" "${real#/usr}"
}

# ---- 1. runtime packages from ldd ------------------------------------------------------------
check_runtime_packages() {
  local exe needed resolved lib path libs=() paths=() sanitizer
  for exe in symscape-server symscape-client; do
    [ -x "$BIN_DIR/$exe" ] || {
      problem "$BIN_DIR/$exe is not built"
      return
    }
    # A SYMSCAPE_SANITIZERS build links the compiler's sanitizer runtimes (libasan, libubsan,
    # libtsan), which no runtime image should carry: the image is built from a plain Release
    # build, so comparing its package list with these binaries would only report the runtimes.
    sanitizer="$(objdump -p "$BIN_DIR/$exe" |
      awk '$1 == "NEEDED" && $2 ~ /^lib(asan|ubsan|tsan|lsan|msan)\.so/ { print $2 }' | tr '\n' ' ')"
    if [ -n "$sanitizer" ]; then
      log "runtime packages NOT checked: $BIN_DIR/$exe is a sanitizer build (links ${sanitizer% });" \
        "run this check against a Release build"
      return 0
    fi
    resolved="$(ldd "$BIN_DIR/$exe")"
    if grep 'not found' >/dev/null <<<"$resolved"; then
      problem "$exe: ldd reports missing libraries: $(grep 'not found' <<<"$resolved" | tr -s ' \t' ' ')"
    fi
    needed="$(objdump -p "$BIN_DIR/$exe" | awk '$1 == "NEEDED" { print $2 }')"
    for lib in $needed; do
      # "libx.so.1 => /path (0x...)", or "/lib64/ld-linux-x86-64.so.2 (0x...)" for the loader
      path="$(awk -v l="$lib" '
        found { next }
        $1 == l && $2 == "=>" { print $3; found = 1; next }
        substr($1, length($1) - length(l)) == "/" l { print $1; found = 1 }' <<<"$resolved")"
      if [ -z "$path" ] || [ ! -e "$path" ]; then
        problem "$exe: ldd does not resolve $lib"
        continue
      fi
      local cands
      cands="$(candidate_paths "$path" | tr '\n' ' ')"
      libs+=("$exe $lib $cands")
      # shellcheck disable=SC2206  # the candidates are paths without spaces
      paths+=($cands)
    done
  done
  # One dpkg query for every candidate path ("pkg[:arch][, pkg2...]: /path" for those it knows),
  # then each library's owner: the package of its first candidate path dpkg knows.
  local owners table want=() exe_name lib_name first owner
  owners="$(dpkg-query -S "${paths[@]}" 2>/dev/null || true)"
  table="$(awk '
    NR == FNR { pkg = $1; sub(/[:,].*/, "", pkg); if (!($NF in own)) own[$NF] = pkg; next }
    { o = "-"; for (i = 3; i <= NF; i++) if ($i in own) { o = own[$i]; break }
      print $1, $2, $3, o }' <(printf '%s\n' "$owners") <(printf '%s\n' "${libs[@]}"))"
  while read -r exe_name lib_name first owner; do
    if [ "$owner" = "-" ]; then
      problem "$exe_name: no Debian package owns $first ($lib_name)"
      continue
    fi
    want+=("$owner")
  done <<<"$table"
  local expected actual
  expected="$(printf '%s\n' "${want[@]}" | sort -u)"
  actual="$(dockerfile_packages runtime-packages)"
  if [ "$expected" != "$actual" ]; then
    problem "deploy/Dockerfile runtime packages differ from what the binaries link" \
      "(< ldd/dpkg, > Dockerfile):"
    diff <(printf '%s\n' "$expected") <(printf '%s\n' "$actual") | grep '^[<>]' >&2 || true
  else
    log "runtime packages: $(printf '%s\n' "$expected" | wc -l) packages match ldd"
  fi
}

# ---- 2. build packages within setup.sh's -----------------------------------------------------
check_builder_packages() {
  # shellcheck source=deploy/setup.sh
  source "$SYMSCAPE_ROOT/deploy/setup.sh"
  local p outside=0
  for p in $(dockerfile_packages builder-packages); do
    # Not `printf | grep -q`: grep -q stops reading at the first match, and under pipefail the
    # writer's SIGPIPE would turn a found package into a missing one.
    if ! grep -xF "$p" >/dev/null <<<"$(printf '%s\n' "${SYMSCAPE_APT_PACKAGES[@]}")"; then
      problem "deploy/Dockerfile build package $p is not in deploy/setup.sh"
      outside=1
    fi
  done
  [ "$outside" -eq 0 ] && log "build packages: all in deploy/setup.sh"
  return 0
}

# ---- 3. manifests ----------------------------------------------------------------------------
check_manifests() {
  if ! python3 -c 'import yaml' >/dev/null 2>&1; then
    log "manifests NOT checked: python3 with PyYAML is not installed"
    return 0
  fi
  local out rc=0
  out="$(python3 - "$K8S" <<'PY'
import glob, os, re, sys
import yaml

k8s = sys.argv[1]
errors = []
docs = {}
for path in sorted(glob.glob(os.path.join(k8s, "*.yaml"))):
    name = os.path.basename(path)
    try:
        with open(path) as f:
            docs[name] = [d for d in yaml.safe_load_all(f) if d is not None]
    except yaml.YAMLError as e:
        errors.append(f"{name}: does not parse: {e}")
if errors:
    print("\n".join(errors))
    sys.exit(1)

objects = {}
for name, items in docs.items():
    if name in ("envoy.yaml", "kustomization.yaml"):
        continue
    for o in items:
        for key in ("apiVersion", "kind", "metadata"):
            if key not in o:
                errors.append(f"{name}: an object has no {key}")
        objects[(o.get("kind"), o.get("metadata", {}).get("name"))] = (name, o)

kust = docs.get("kustomization.yaml", [{}])[0]
listed = set(kust.get("resources", [])) | {f for g in kust.get("configMapGenerator", [])
                                           for f in g.get("files", [])}
for name in docs:
    if name != "kustomization.yaml" and name not in listed:
        errors.append(f"kustomization.yaml does not list {name}")
for name in listed:
    if name not in docs:
        errors.append(f"kustomization.yaml lists {name}, which does not exist")

def get(kind, name):
    if (kind, name) not in objects:
        errors.append(f"no {kind} {name}")
        return None
    return objects[(kind, name)][1]

dep = get("Deployment", "symscape")
svc = get("Service", "symscape-headless")
hpa = get("HorizontalPodAutoscaler", "symscape")
pdb = get("PodDisruptionBudget", "symscape")
if dep:
    spec = dep["spec"]
    labels = spec["template"]["metadata"]["labels"]
    if spec["selector"]["matchLabels"].items() - labels.items():
        errors.append("Deployment selector does not match its pod labels")
    c = spec["template"]["spec"]["containers"][0]
    args = c.get("args", [])
    ports = {p["name"]: p["containerPort"] for p in c.get("ports", [])}
    grpc_port = ports.get("grpc")
    listen = args[args.index("--listen") + 1] if "--listen" in args else "0.0.0.0:50051"
    if grpc_port is None or not listen.endswith(f":{grpc_port}"):
        errors.append(f"container port grpc={grpc_port} is not the --listen port ({listen})")
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        p = c.get(probe)
        if not p or "grpc" not in p:
            errors.append(f"{probe}: not a native grpc probe")
        elif p["grpc"].get("port") != grpc_port:
            errors.append(f"{probe}: port {p['grpc'].get('port')} is not the gRPC port {grpc_port}")
        elif p["grpc"].get("service", "") not in ("", "symscape.v1.BodyModelService"):
            errors.append(f"{probe}: unknown health service {p['grpc']['service']}")
    grace = float(args[args.index("--grace-s") + 1]) if "--grace-s" in args else 10.0
    drain = float(args[args.index("--drain-s") + 1]) if "--drain-s" in args else 1.0
    pre_stop = 0.0
    cmd = c.get("lifecycle", {}).get("preStop", {}).get("exec", {}).get("command", [])
    if cmd[:1] == ["sleep"]:
        pre_stop = float(cmd[1])
    tgps = spec["template"]["spec"].get("terminationGracePeriodSeconds", 30)
    if not tgps > pre_stop + drain + grace:
        errors.append(f"terminationGracePeriodSeconds {tgps} <= preStop {pre_stop} + --drain-s {drain}"
                      f" + --grace-s {grace}")
    res = c.get("resources", {})
    if "memory" not in res.get("requests", {}) or "memory" not in res.get("limits", {}):
        errors.append("the server container has no memory request and limit")
    if "--workers" not in args:
        errors.append("no --workers: the server would size its pool from the node's CPUs")
    sc = spec["template"]["spec"].get("securityContext", {})
    if not sc.get("runAsNonRoot"):
        errors.append("the pod does not require a non-root user")
if svc and dep:
    if svc["spec"].get("clusterIP") != "None":
        errors.append("symscape-headless is not headless (clusterIP: None)")
    if svc["spec"]["selector"].items() - labels.items():
        errors.append("symscape-headless selects other pods than the Deployment's")
    for p in svc["spec"]["ports"]:
        if p.get("targetPort") not in ("grpc", grpc_port):
            errors.append(f"symscape-headless targets port {p.get('targetPort')}")
if hpa and hpa["spec"]["scaleTargetRef"]["name"] != "symscape":
    errors.append("the HPA does not scale the symscape Deployment")
if pdb and dep and pdb["spec"]["selector"]["matchLabels"].items() - labels.items():
    errors.append("the PodDisruptionBudget selects other pods than the Deployment's")
if hpa and pdb and "minAvailable" in pdb["spec"] and pdb["spec"]["minAvailable"] >= hpa["spec"]["minReplicas"]:
    errors.append("PodDisruptionBudget minAvailable blocks every voluntary disruption at minReplicas")

envoy = docs.get("envoy.yaml", [None])[0]
if envoy is None:
    errors.append("no envoy.yaml")
else:
    clusters = envoy["static_resources"]["clusters"]
    for cl in clusters:
        opts = cl.get("typed_extension_protocol_options", {}).get(
            "envoy.extensions.upstreams.http.v3.HttpProtocolOptions", {})
        if "http2_protocol_options" not in opts.get("explicit_http_config", {}):
            errors.append(f"envoy cluster {cl['name']}: upstream is not HTTP/2")
        if not any("grpc_health_check" in h for h in cl.get("health_checks", [])):
            errors.append(f"envoy cluster {cl['name']}: no gRPC health check")
        for ep in cl["load_assignment"]["endpoints"]:
            for lb in ep["lb_endpoints"]:
                sa = lb["endpoint"]["address"]["socket_address"]
                if svc and sa["address"] == svc["metadata"]["name"] and \
                        sa["port_value"] != svc["spec"]["ports"][0]["port"]:
                    errors.append("envoy upstream port is not the headless Service's port")
        hc = cl.get("health_checks", [])
        if any(not h.get("timeout") or not h.get("interval") for h in hc):
            errors.append(f"envoy cluster {cl['name']}: a health check without timeout or interval")
        if "connect_timeout" not in cl:
            errors.append(f"envoy cluster {cl['name']}: no connect_timeout")
    names = {cl["name"] for cl in clusters}
    listener_ports = set()
    for l in envoy["static_resources"]["listeners"]:
        listener_ports.add(l["address"]["socket_address"]["port_value"])
        for fc in l["filter_chains"]:
            for f in fc["filters"]:
                tc = f["typed_config"]
                for vh in tc["route_config"]["virtual_hosts"]:
                    for r in vh["routes"]:
                        if r["route"]["cluster"] not in names:
                            errors.append(f"envoy route to unknown cluster {r['route']['cluster']}")
                # Envoy rejects a filter chain whose last HTTP filter is not a terminal one.
                hf = tc.get("http_filters", [])
                if not hf or hf[-1].get("name") != "envoy.filters.http.router":
                    errors.append(f"envoy listener {l['name']}: the last HTTP filter is not the router")
    # Every typed_config names its proto type; Envoy refuses one without "@type".
    def typed_configs(node, where):
        if isinstance(node, dict):
            for k, v in node.items():
                if k == "typed_config" or (k == "typed_extension_protocol_options" and isinstance(v, dict)):
                    for item in ([v] if k == "typed_config" else v.values()):
                        t = item.get("@type", "") if isinstance(item, dict) else ""
                        if not t.startswith("type.googleapis.com/envoy."):
                            errors.append(f"envoy {where}: a {k} without an envoy '@type' ({t or 'none'})")
                typed_configs(v, where)
        elif isinstance(node, list):
            for v in node:
                typed_configs(v, where)
    typed_configs(envoy, "config")
    # The Envoy Deployment: reads this file from the generated ConfigMap, on the listener's port,
    # behind the "symscape" Service.
    edep = get("Deployment", "symscape-envoy")
    esvc = get("Service", "symscape")
    if edep:
        espec = edep["spec"]["template"]["spec"]
        ec = espec["containers"][0]
        eargs = ec.get("args", [])
        cfg = eargs[eargs.index("-c") + 1] if "-c" in eargs else ""
        mounts = {m["mountPath"].rstrip("/"): m["name"] for m in ec.get("volumeMounts", [])}
        vols = {v["name"]: v for v in espec.get("volumes", [])}
        gens = {g["name"]: g.get("files", []) for g in kust.get("configMapGenerator", [])}
        vol = vols.get(mounts.get(os.path.dirname(cfg), ""), {})
        cm = vol.get("configMap", {}).get("name")
        if os.path.basename(cfg) != "envoy.yaml" or cm is None:
            errors.append(f"symscape-envoy: -c {cfg or '(none)'} is not envoy.yaml in a mounted ConfigMap")
        elif "envoy.yaml" not in gens.get(cm, []):
            errors.append(f"symscape-envoy mounts ConfigMap {cm}, which kustomization.yaml does not generate from envoy.yaml")
        eports = {p["name"]: p["containerPort"] for p in ec.get("ports", [])}
        if set(eports.values()) != listener_ports:
            errors.append(f"symscape-envoy container ports {sorted(eports.values())} are not the envoy listener ports {sorted(listener_ports)}")
        elabels = edep["spec"]["template"]["metadata"]["labels"]
        if esvc:
            if esvc["spec"]["selector"].items() - elabels.items():
                errors.append("the symscape Service selects other pods than symscape-envoy's")
            for p in esvc["spec"]["ports"]:
                if p.get("targetPort") not in eports and p.get("targetPort") not in eports.values():
                    errors.append(f"the symscape Service targets port {p.get('targetPort')}, which Envoy does not expose")
print("\n".join(errors) if errors else f"{len(docs)} files, {len(objects)} objects consistent")
sys.exit(1 if errors else 0)
PY
  )" || rc=$?
  if [ "$rc" -ne 0 ]; then
    while IFS= read -r line; do problem "deploy/k8s: $line"; done <<<"$out"
  else
    log "manifests: $out"
  fi
}

# kubectl (when installed) builds the kustomization offline: the files exist and are resources.
check_kustomize() {
  if ! command -v kubectl >/dev/null 2>&1; then
    log "kustomization NOT built: kubectl is not installed"
    return 0
  fi
  local out
  if out="$(kubectl kustomize "$K8S" 2>&1)"; then
    log "kustomization: kubectl kustomize builds $(grep -c '^kind:' <<<"$out") objects"
  else
    problem "kubectl kustomize deploy/k8s failed: $out"
  fi
}

# SYMSCAPE_DEPLOY_CHECKS: which checks to run (default all; "manifests" runs only 3, the part
# that reads SYMSCAPE_K8S_DIR).
case "${SYMSCAPE_DEPLOY_CHECKS:-all}" in
  all)
    check_runtime_packages
    check_builder_packages
    ;;
  manifests) ;;
  *) die "SYMSCAPE_DEPLOY_CHECKS=${SYMSCAPE_DEPLOY_CHECKS}: expected all or manifests" ;;
esac
check_manifests
check_kustomize
if [ "$failures" -gt 0 ]; then
  log "$failures problem(s)"
  exit 1
fi
log "deploy checks passed"
