# Release binaries of harl in a slim image.
#   docker build -t harl .
#   docker run --rm -v "$PWD:/data" harl label /data/in.mcap -o /data/out.mcap
FROM rust:1.95-slim-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bins

FROM debian:bookworm-slim
RUN useradd --system --uid 10001 harl
COPY --from=build /src/target/release/harl /usr/local/bin/harl
USER harl
ENTRYPOINT ["harl"]
