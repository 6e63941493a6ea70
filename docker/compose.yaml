# docker compose -f docker/compose.yaml up --build              (CPU)
# docker compose -f docker/compose.yaml --profile gpu up --build  (CUDA)
#
# Set EMBED_SERVER_MODEL to a hub id (cached in the `hf-cache` volume) and,
# to require a key, EMBED_SERVER_API_KEY. The port is published on
# localhost only; put a proxy in front to expose it.
x-server: &server
  environment:
    EMBED_SERVER_MODEL: ${EMBED_SERVER_MODEL:-openai/clip-vit-base-patch16}
    EMBED_SERVER_REVISION: ${EMBED_SERVER_REVISION:-main}
    EMBED_SERVER_DTYPE: ${EMBED_SERVER_DTYPE:-f32}
    EMBED_SERVER_MAX_BATCH_SIZE: ${EMBED_SERVER_MAX_BATCH_SIZE:-32}
    EMBED_SERVER_API_KEY: ${EMBED_SERVER_API_KEY:-}
    HF_HUB_OFFLINE: ${HF_HUB_OFFLINE:-0}
    RUST_LOG: ${RUST_LOG:-info}
  volumes:
    - hf-cache:/data/hf
  # SIGTERM drains in-flight requests (--drain-secs 30) before the kill.
  stop_grace_period: 40s
  restart: unless-stopped

services:
  embed-server:
    <<: *server
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: promptlam/embed-server:cpu
    ports:
      - "127.0.0.1:${EMBED_SERVER_PORT:-8080}:8080"

  embed-server-cuda:
    <<: *server
    profiles: ["gpu"]
    build:
      context: ..
      dockerfile: docker/Dockerfile.cuda
    image: promptlam/embed-server:cuda
    environment:
      EMBED_SERVER_MODEL: ${EMBED_SERVER_MODEL:-allenai/Molmo-7B-D-0924}
      EMBED_SERVER_DTYPE: ${EMBED_SERVER_DTYPE:-bf16}
      EMBED_SERVER_DEVICE: cuda
      EMBED_SERVER_API_KEY: ${EMBED_SERVER_API_KEY:-}
      HF_HUB_OFFLINE: ${HF_HUB_OFFLINE:-0}
      RUST_LOG: ${RUST_LOG:-info}
    ports:
      - "127.0.0.1:${EMBED_SERVER_PORT:-8080}:8080"
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

volumes:
  hf-cache:
