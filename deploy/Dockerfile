# syntax=docker/dockerfile:1
# sensloc, CPU image. Build from the repository root:
#   docker build -f deploy/Dockerfile -t sensloc:0.1.0 .
# The build stage installs ONNX Runtime with the project's own scripts/setup.sh and builds with the
# same cargo flags as CI (.ci/run → scripts/test.sh), so the image and CI cannot drift apart;
# scripts/validate_deploy.sh checks that in CI.
ARG RUST_VERSION=1.95
# Must equal ORT_VERSION in scripts/setup.sh (checked by scripts/validate_deploy.sh and below).
ARG ORT_VERSION=1.31.1

FROM rust:${RUST_VERSION}-bookworm AS build
ARG ORT_VERSION
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-venv \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src
# ONNX Runtime first: its layer survives source edits.
COPY scripts/setup.sh scripts/setup.sh
RUN bash scripts/setup.sh \
 && .venv/bin/python -c "import onnxruntime as o, sys; sys.exit(0 if o.__version__ == '${ORT_VERSION}' else 'setup.sh installed ONNX Runtime ' + o.__version__ + ', the Dockerfile pins ${ORT_VERSION}')"
COPY . .
RUN cargo build --release --locked
# The runtime layout mirrors the source tree, so the binary finds its model next to itself
# (models/xfeat/xfeat_dynamic.onnx under the executable's folder); ORT_DYLIB_PATH names the library.
RUN mkdir -p /out/sensloc/third_party/onnxruntime /out/sensloc/models /out/maps \
 && cp target/release/sensloc /out/sensloc/sensloc \
 && cp -a third_party/onnxruntime/libonnxruntime.so* /out/sensloc/third_party/onnxruntime/ \
 && cp -a models/xfeat /out/sensloc/models/xfeat \
 && cp -a maps/lund /out/maps/lund

FROM debian:bookworm-slim AS runtime
ARG ORT_VERSION
LABEL org.opencontainers.image.title="sensloc" \
      org.opencontainers.image.description="Visual localization server with mobile sensor priors (SensLoc)" \
      io.sensloc.onnxruntime.version="${ORT_VERSION}"
# libonnxruntime needs libstdc++; nothing else (no TLS in the binary: terminate TLS at the ingress).
RUN apt-get update \
 && apt-get install -y --no-install-recommends libstdc++6 \
 && rm -rf /var/lib/apt/lists/* \
 && groupadd --system --gid 10001 sensloc \
 && useradd --system --uid 10001 --gid 10001 --no-create-home --home-dir /nonexistent --shell /usr/sbin/nologin sensloc
COPY --from=build /out/sensloc /opt/sensloc
# The demo map as a default; mount your bundles over /maps (read-only is fine).
COPY --from=build /out/maps /maps
COPY deploy/sensloc.toml /etc/sensloc/sensloc.toml
ENV ORT_DYLIB_PATH=/opt/sensloc/third_party/onnxruntime/libonnxruntime.so \
    SENSLOC_CONFIG=/etc/sensloc/sensloc.toml \
    SENSLOC_LOG_FORMAT=json
WORKDIR /opt/sensloc
USER 10001:10001
EXPOSE 8080/tcp 50051/tcp
# The slim image has no curl: the binary checks itself. /healthz answers from the first second
# (start-up included); Kubernetes uses /readyz for readiness.
HEALTHCHECK --interval=15s --timeout=5s --start-period=60s --retries=3 \
  CMD ["/opt/sensloc/sensloc", "healthcheck", "--url", "http://127.0.0.1:8080/healthz", "--timeout-s", "3"]
# SIGTERM starts the server's drain (SENSLOC_DRAIN_TIMEOUT_S, default 30 s).
STOPSIGNAL SIGTERM
ENTRYPOINT ["/opt/sensloc/sensloc"]
CMD ["serve"]
