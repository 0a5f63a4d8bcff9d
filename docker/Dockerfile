# The changedet server image. Build from the repository root:
#   docker build -f docker/Dockerfile -t changedet .
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --bin changedet

FROM python:3.11-slim-bookworm AS onnxruntime
RUN pip download --no-deps --only-binary=:all: -d /wheels "onnxruntime==1.31.1" \
 && python -c 'import glob, zipfile; zipfile.ZipFile(glob.glob("/wheels/onnxruntime-*.whl")[0]).extract("onnxruntime/capi/libonnxruntime.so.1.31.1", "/ort")'

FROM debian:bookworm-slim
RUN useradd --system --home /var/lib/changedet changedet && mkdir -p /var/lib/changedet && chown changedet /var/lib/changedet
COPY --from=build /src/target/release/changedet /usr/local/bin/changedet
COPY --from=onnxruntime /ort/onnxruntime/capi/libonnxruntime.so.1.31.1 /usr/local/lib/libonnxruntime.so.1.31.1
ENV ORT_DYLIB_PATH=/usr/local/lib/libonnxruntime.so.1.31.1 \
    CHANGEDET__SERVER__HTTP_ADDR=0.0.0.0:8080 \
    CHANGEDET__SERVER__GRPC_ADDR=0.0.0.0:50051 \
    CHANGEDET__STORAGE__DATABASE_URL=sqlite:///var/lib/changedet/changedet.db \
    CHANGEDET__STORAGE__BLOB_DIR=/var/lib/changedet/blobs \
    CHANGEDET__LOG__FORMAT=json
USER changedet
WORKDIR /var/lib/changedet
EXPOSE 8080 50051
# No authentication exists yet: listening beyond loopback must be opted into explicitly
# (CHANGEDET__SERVER__ALLOW_REMOTE_WITHOUT_AUTH=true), and only behind a trusted network.
ENTRYPOINT ["changedet", "serve"]
