# embed-server, CPU build. From the repository root:
#   docker compose -f docker/compose.yaml up --build
# The image holds only the server binary; models come from the hub cache
# volume (HF_HOME) or a mounted folder.
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked -p embed-server \
 && cp target/release/embed-server /usr/local/bin/embed-server

FROM debian:bookworm-slim
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates curl \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --create-home --uid 10001 embed
COPY --from=build /usr/local/bin/embed-server /usr/local/bin/embed-server
USER embed
ENV HF_HOME=/data/hf \
    EMBED_SERVER_HOST=0.0.0.0 \
    EMBED_SERVER_PORT=8080
EXPOSE 8080
HEALTHCHECK --interval=10s --timeout=3s --start-period=600s \
  CMD curl -fsS http://127.0.0.1:8080/health/ready || exit 1
ENTRYPOINT ["embed-server"]
