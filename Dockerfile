# Release binaries of harl in a slim image, with onnxruntime's shared library so that
# `--engine auto` (the default) runs the UNet on onnxruntime.
#   docker build -t harl .
#   docker run --rm -v "$PWD:/data" harl label /data/in.mcap -o /data/out.mcap
FROM rust:1.95-slim-bookworm AS build
WORKDIR /src
COPY . .
# The dist profile: thin LTO and 4 codegen units (README, "Build profiles"); with the
# `cloud` feature, so that jobs read and write buckets (README, "Object storage").
RUN cargo build --profile dist --locked --bins --features cloud

# onnxruntime's library, taken out of the wheel the tests use (no other download).
FROM python:3.11-slim-bookworm AS ort
RUN pip download --no-deps --only-binary=:all: --dest /wheels onnxruntime==1.32.0 \
 && python -c "import glob, zipfile; z = zipfile.ZipFile(glob.glob('/wheels/onnxruntime-*.whl')[0]); z.extract('onnxruntime/capi/libonnxruntime.so.1.32.0', '/ort')"

FROM debian:bookworm-slim
RUN apt-get update \
 && apt-get install -y --no-install-recommends libstdc++6 ca-certificates \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 harl
COPY --from=build /src/target/dist/harl /usr/local/bin/harl
COPY --from=ort /ort/onnxruntime/capi/libonnxruntime.so.1.32.0 /usr/local/lib/libonnxruntime.so.1.32.0
ENV ORT_DYLIB_PATH=/usr/local/lib/libonnxruntime.so.1.32.0
USER harl
ENTRYPOINT ["harl"]
