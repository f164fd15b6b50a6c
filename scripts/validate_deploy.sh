#!/usr/bin/env bash
# CI check of deploy/ (no Docker engine or cluster needed; ~10-30 s):
#  1. drift: the Dockerfiles install and build exactly as CI does (.ci/run → scripts/setup.sh,
#     scripts/test.sh's cargo flags), with the ONNX Runtime version pinned in scripts/setup.sh;
#     then proves the check can fail, by running it on deliberately broken copies;
#  2. every kustomization under deploy/k8s renders with `kubectl kustomize` and validates with
#     kubernetes-validate --strict against Kubernetes $K8S_VERSION, plus semantic checks
#     (scripts/check_k8s_render.py); a manifest with an unknown field must be rejected.
# Installs what it lacks: kubectl (Debian kubernetes-client via apt-get) and the pinned
# kubernetes-validate into .venv. Env: KUBECTL (a kubectl to use), K8S_VERSION.
set -euo pipefail
cd "$(dirname "$0")/.."
K8S_VERSION=${K8S_VERSION:-1.32.0}
# kubernetes-validate ships its JSON schemas (1.25 … 1.34) in the wheel: validation is offline.
VALIDATE_PKGS=(kubernetes-validate==1.34.1 PyYAML==6.0.4 jsonschema==4.26.0 jsonschema-specifications==2025.9.1
  referencing==0.37.0 rpds-py==2026.9.1 attrs==26.1.0 importlib_resources==7.1.0)
fail() { echo "validate_deploy: FAIL: $*" >&2; exit 1; }

# ---------------------------------------------------------------------------------------------
# 1. Drift between the Dockerfiles and CI's install/build steps.
# drift_check DOCKERFILE CI_RUN SETUP_SH TEST_SH GPU(0|1): prints one "DRIFT:" line per problem.
drift_check() {
  local df=$1 ci=$2 setup=$3 test=$4 gpu=$5 n=0
  local d; d() { echo "DRIFT: $df: $*"; n=$((n + 1)); }
  # CI installs with `bash scripts/setup.sh` (flags, if any, are the image's variant).
  local ci_setup; ci_setup=$(grep -Eo 'bash scripts/setup\.sh[^;&|]*' "$ci" | head -1 | sed 's/[[:space:]]*$//')
  [ -n "$ci_setup" ] || d "$ci no longer runs 'bash scripts/setup.sh': update the Dockerfiles and this check together"
  local want_setup="bash scripts/setup.sh"; [ "$gpu" = 1 ] && want_setup="bash scripts/setup.sh --gpu"
  grep -Eq "^RUN ${want_setup}( |\$)" "$df" || d "must install ONNX Runtime with 'RUN ${want_setup}' as $ci does ('${ci_setup}')"
  grep -Eq '^COPY scripts/setup\.sh ' "$df" || d "must COPY scripts/setup.sh into the build stage"
  grep -Eq 'pip install|onnxruntime-[0-9]|wget|curl .*onnxruntime' "$df" && d "installs ONNX Runtime by itself (pip/wget/curl) instead of through scripts/setup.sh"
  grep -Eq 'python3-venv' "$df" || d "setup.sh needs python3-venv in the build stage"
  # cargo: the flags CI builds with (--locked etc.) + --release (+ --features cuda for GPU).
  local ci_cargo; ci_cargo=$(grep -Eo 'cargo (test|build)[^"]*' "$test" | head -1)
  [ -n "$ci_cargo" ] || d "no cargo command found in $test"
  local build; build=$(grep -E '^RUN .*cargo build' "$df" | head -1)
  [ -n "$build" ] || d "no 'RUN cargo build' line"
  for flag in --locked --frozen --offline; do
    if grep -q -- "$flag" <<<"$ci_cargo" && ! grep -q -- "$flag" <<<"$build"; then
      d "CI builds with $flag ('$ci_cargo') but the Dockerfile's build does not ('$build')"
    fi
  done
  grep -q -- '--release' <<<"$build" || d "the image must be a --release build ('$build')"
  if [ "$gpu" = 1 ]; then
    grep -q -- '--features cuda' <<<"$build" || d "the CUDA image must build with --features cuda ('$build')"
  elif grep -q -- '--features' <<<"$build"; then
    d "the CPU image builds with extra features ('$build'); CI tests the default features"
  fi
  # ONNX Runtime: one version everywhere.
  local ort_setup ort_df
  ort_setup=$(sed -nE 's/^ORT_VERSION=([0-9.]+).*/\1/p' "$setup" | head -1)
  ort_df=$(sed -nE 's/^ARG ORT_VERSION=([0-9.]+).*/\1/p' "$df" | head -1)
  [ -n "$ort_setup" ] || d "no ORT_VERSION=... in $setup"
  [ "$ort_df" = "$ort_setup" ] || d "ARG ORT_VERSION=${ort_df:-<none>} but $setup pins ORT_VERSION=${ort_setup}"
  grep -q 'o.__version__ == .${ORT_VERSION}.' "$df" || d "must assert at build time that setup.sh installed ORT_VERSION"
  # The library setup.sh writes is the one the image ships and ORT_DYLIB_PATH names.
  local libdir=third_party/onnxruntime; [ "$gpu" = 1 ] && libdir=third_party/onnxruntime-gpu
  grep -q "$libdir" "$setup" || d "$setup no longer writes $libdir"
  grep -Eq "cp .*${libdir}/" "$df" || d "does not copy $libdir/ into the runtime stage"
  grep -Eq "ORT_DYLIB_PATH=/opt/sensloc/${libdir}/libonnxruntime\.so" "$df" || d "ORT_DYLIB_PATH must be /opt/sensloc/${libdir}/libonnxruntime.so"
  # Rust toolchain: at least the crate's rust-version.
  local msrv rv
  msrv=$(sed -nE 's/^rust-version *= *"([0-9.]+)".*/\1/p' Cargo.toml)
  rv=$(sed -nE 's/^ARG RUST_VERSION=([0-9.]+).*/\1/p' "$df" | head -1)
  if [ -z "$rv" ] || [ "$(printf '%s\n%s\n' "$msrv" "$rv" | sort -V | head -1)" != "$msrv" ]; then
    d "ARG RUST_VERSION=${rv:-<none>} is below Cargo.toml rust-version ${msrv}"
  fi
  # Runtime stage: non-root, the ports and the self-healthcheck on the configured HTTP port.
  local http_port; http_port=$(sed -nE 's/^http_addr *= *"[^"]*:([0-9]+)".*/\1/p' deploy/sensloc.toml)
  grep -Eq '^USER [1-9][0-9]*(:[0-9]+)?$' "$df" || d "the runtime stage must run as a numeric non-root USER"
  grep -Eq "^EXPOSE .*\b${http_port}/tcp\b" "$df" || d "EXPOSE lacks the HTTP port ${http_port} of deploy/sensloc.toml"
  grep -Eq '^EXPOSE .*\b50051/tcp\b' "$df" || d "EXPOSE lacks the gRPC port 50051"
  grep -Eq "^HEALTHCHECK " "$df" || d "no HEALTHCHECK"
  grep -q "\"http://127.0.0.1:${http_port}/healthz\"" "$df" || d "HEALTHCHECK must call sensloc healthcheck on port ${http_port}"
  grep -q '/etc/sensloc/sensloc.toml' "$df" || d "must install deploy/sensloc.toml as /etc/sensloc/sensloc.toml"
  for src in $(sed -nE 's/^COPY ([^-][^ ]*) .*/\1/p' "$df"); do
    [ "$src" = "." ] || [ -e "$src" ] || d "COPY source $src does not exist"
  done
  return "$n"
}

# .dockerignore must keep host builds/installs out, or an image could ship them and hide drift.
for p in target/ .venv third_party/onnxruntime third_party/onnxruntime-gpu; do
  grep -qxF "$p" .dockerignore || grep -qxF "${p%/}/" .dockerignore || fail ".dockerignore does not exclude $p"
done

echo "== drift: deploy/Dockerfile{,.cuda} vs .ci/run, scripts/setup.sh, scripts/test.sh"
out=$( { drift_check deploy/Dockerfile .ci/run scripts/setup.sh scripts/test.sh 0 || true
         drift_check deploy/Dockerfile.cuda .ci/run scripts/setup.sh scripts/test.sh 1 || true; } )
if [ -n "$out" ]; then echo "$out" >&2; fail "the Dockerfiles drifted from CI's install steps (fix the Dockerfile or this check, together)"; fi
echo "ok: both Dockerfiles run scripts/setup.sh, build --release --locked, pin ONNX Runtime $(sed -nE 's/^ORT_VERSION=([0-9.]+).*/\1/p' scripts/setup.sh)"

# The check must be able to fail: each mutation of a copy must produce a DRIFT line.
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
mutate() {  # mutate NAME FILE SED-EXPR  (FILE is one of dockerfile|setup|test)
  cp deploy/Dockerfile "$tmp/Dockerfile"; cp scripts/setup.sh "$tmp/setup.sh"; cp scripts/test.sh "$tmp/test.sh"
  case $2 in dockerfile) sed -i -E "$3" "$tmp/Dockerfile" ;; setup) sed -i -E "$3" "$tmp/setup.sh" ;; test) sed -i -E "$3" "$tmp/test.sh" ;; esac
  if drift_check "$tmp/Dockerfile" .ci/run "$tmp/setup.sh" "$tmp/test.sh" 0 >/dev/null; then
    fail "self-test: the drift check missed: $1"
  fi
}
mutate "no --locked" dockerfile 's/cargo build --release --locked/cargo build --release/'
mutate "pip instead of setup.sh" dockerfile 's#^RUN bash scripts/setup.sh#RUN pip install onnxruntime==1.31.1 \&\& true#'
mutate "ORT bumped in setup.sh only" setup 's/^ORT_VERSION=[0-9.]+/ORT_VERSION=9.99.0/'
mutate "CI adds --frozen" test 's/cargo test --workspace --locked/cargo test --workspace --locked --frozen/'
mutate "root user" dockerfile 's/^USER .*/USER root/'
mutate "debug build" dockerfile 's/cargo build --release --locked/cargo build --locked/'
echo "ok: self-test, the drift check fails on 6 deliberate drifts"

# ---------------------------------------------------------------------------------------------
# 2. Render and validate every kustomization.
KUBECTL=${KUBECTL:-$(command -v kubectl || true)}
if [ -z "$KUBECTL" ]; then
  echo "== installing kubectl (Debian kubernetes-client)"
  SUDO=; [ "$(id -u)" = 0 ] || SUDO=sudo
  $SUDO apt-get install -y -q kubernetes-client >/dev/null 2>&1 \
    || { $SUDO apt-get update -q >/dev/null && $SUDO apt-get install -y -q kubernetes-client >/dev/null; } \
    || fail "cannot install kubernetes-client; set KUBECTL to a kubectl binary"
  KUBECTL=$(command -v kubectl) || fail "kubernetes-client installed no kubectl"
fi
[ -x .venv/bin/python ] || python3 -m venv .venv
if ! .venv/bin/kubernetes-validate --version 2>/dev/null | grep -q "${VALIDATE_PKGS[0]#*==}"; then
  echo "== installing ${VALIDATE_PKGS[0]} into .venv"
  .venv/bin/pip install -q --disable-pip-version-check "${VALIDATE_PKGS[@]}"
fi
.venv/bin/python -c "import kubernetes_validate.utils as u, sys; v='$K8S_VERSION'; sys.exit(0 if u.major_minor(v) in [u.major_minor(x) for x in u.all_versions()] else 'kubernetes-validate has no offline schemas for ' + v)"
echo "== kustomize: $("$KUBECTL" version --client 2>/dev/null | head -1); schemas: Kubernetes $K8S_VERSION (strict)"

# A manifest with an unknown field must fail strict validation (the validator really runs).
printf 'apiVersion: v1\nkind: Service\nmetadata: {name: x}\nspec:\n  ports: [{port: 80}]\n  selectr: {a: b}\n' >"$tmp/bad.yaml"
if .venv/bin/kubernetes-validate --strict --quiet -k "$K8S_VERSION" "$tmp/bad.yaml" >/dev/null 2>&1; then
  fail "self-test: kubernetes-validate --strict accepted an unknown field"
fi

count=0
while IFS= read -r k; do
  dir=$(dirname "$k"); name=${dir#deploy/k8s/}
  out="$tmp/$(echo "$name" | tr / _).yaml"
  # kustomize's deprecation notices (commonLabels, bases) go to stderr; keep them out of the log.
  "$KUBECTL" kustomize "$dir" >"$out" 2>"$tmp/err" || { cat "$tmp/err" >&2; fail "kubectl kustomize $dir"; }
  .venv/bin/kubernetes-validate --strict --quiet -k "$K8S_VERSION" "$out" || fail "$dir: schema validation (Kubernetes $K8S_VERSION)"
  .venv/bin/python scripts/check_k8s_render.py "$out" "$dir" || fail "$dir: semantic checks"
  printf 'ok: %-34s %2d objects: %s\n' "$dir" "$(grep -c '^kind:' "$out")" "$(grep '^kind:' "$out" | awk '{print $2}' | sort | uniq -c | awk '{printf "%s×%s ", $2, $1}')"
  count=$((count + 1))
done < <(find deploy/k8s -name kustomization.yaml | sort)
[ "$count" -ge 5 ] || fail "expected at least 5 kustomizations (base + 4 overlays), found $count"
echo "validate_deploy: ok ($count kustomizations, 2 Dockerfiles)"
