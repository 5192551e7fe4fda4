# syntax=docker/dockerfile:1
# geoattn, CPU image. Build from the repository root:
#   docker build -f docker/Dockerfile -t geoattn:cpu .
#   docker run --rm -p 8080:8080 -p 50051:50051 geoattn:cpu
# Every RUN step is a stage of docker/build-steps.sh, which scripts/check-deploy.sh also runs on the host
# (CI has no Docker engine), so the steps are tested even though the image is not built there.

ARG RUST_VERSION=1.95
ARG DEBIAN_RELEASE=bookworm
ARG ORT_VERSION=1.31.1

# --- 1. Rust builder: the release binary ---------------------------------------------------------------
FROM rust:${RUST_VERSION}-slim-${DEBIAN_RELEASE} AS builder
WORKDIR /src
# The context is filtered by the Dockerfile's .dockerignore: Cargo.toml, Cargo.lock, src/, build.rs and proto/
# (once the gRPC API lands), models/*.onnx and the two docker/ scripts.
COPY . ./
COPY docker/build-steps.sh /usr/local/bin/geoattn-build-steps
RUN geoattn-build-steps build /src /out

# --- 2. ONNX Runtime from its PyPI wheel (the C library only, no Python at run time) ----------------------
FROM python:3.11-slim-${DEBIAN_RELEASE} AS ort
ARG ORT_VERSION
ENV ORT_VERSION=${ORT_VERSION}
COPY docker/build-steps.sh /usr/local/bin/geoattn-build-steps
RUN geoattn-build-steps ort-cpu /wheel && geoattn-build-steps ort-libs /wheel /ortroot

# --- 3. Slim runtime ----------------------------------------------------------------------------------
FROM debian:${DEBIAN_RELEASE}-slim AS runtime
ARG ORT_VERSION
ENV ORT_VERSION=${ORT_VERSION}
COPY docker/build-steps.sh docker/healthcheck.sh /tmp/geoattn-build/
COPY --from=builder /out/geoattn /tmp/geoattn-build/bin/geoattn
COPY --from=ort /ortroot/usr/local/lib/geoattn/ /usr/local/lib/geoattn/
COPY models/*.onnx /tmp/geoattn-build/models/
RUN bash /tmp/geoattn-build/build-steps.sh layout /tmp/geoattn-build/bin/geoattn /tmp/geoattn-build/models / \
 && bash /tmp/geoattn-build/build-steps.sh user / \
 && bash /tmp/geoattn-build/build-steps.sh verify / \
 && rm -rf /tmp/geoattn-build

ENV GEOATTN_HTTP_ADDR=0.0.0.0:8080 \
    GEOATTN_GRPC_ADDR=0.0.0.0:50051 \
    GEOATTN_MODELS_DIR=/opt/geoattn/models \
    ORT_DYLIB_PATH=/usr/local/lib/geoattn/libonnxruntime.so \
    RUST_LOG=info
EXPOSE 8080 50051
USER 10001:10001
WORKDIR /opt/geoattn
HEALTHCHECK --interval=15s --timeout=5s --start-period=30s --retries=3 CMD ["/usr/local/bin/geoattn-healthcheck", "/health"]
ENTRYPOINT ["/usr/local/bin/geoattn"]
CMD ["serve", "--models-dir", "/opt/geoattn/models"]
