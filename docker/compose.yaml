# The images come from `make docker` (CPU) and `make docker-cuda` (GPU); see
# README "Deploy with docker compose".
#
#   docker compose -f docker/compose.yaml up -d                    one CPU server on 127.0.0.1:8080
#   docker compose -f docker/compose.yaml --profile gpu up -d embed-server-cuda
#   docker compose -f docker/compose.yaml --profile replicas up -d --scale embed-replica=4 embed-replica
#   docker compose -f docker/compose.yaml --profile replicas run --rm trainer encode --data x.h5 \
#       --server http://embed-replica:8080 ...      (or each replica by name, PROJECT-embed-replica-N)
#
# Set EMBED_SERVER_MODEL to a hub id (cached in the `hf-cache` volume; with
# HF_HUB_OFFLINE=1 only the cache is read) and, to require a key,
# EMBED_SERVER_API_KEY. Ports are published on localhost only; put a proxy
# in front to expose them. (`docker-compose`, Compose v1, reads this file too.)
x-server: &server
  image: promptlam/embed-server:cpu
  environment: &server-env
    EMBED_SERVER_MODEL: ${EMBED_SERVER_MODEL:-openai/clip-vit-base-patch16}
    EMBED_SERVER_REVISION: ${EMBED_SERVER_REVISION:-main}
    EMBED_SERVER_DTYPE: ${EMBED_SERVER_DTYPE:-f32}
    EMBED_SERVER_MAX_BATCH_SIZE: ${EMBED_SERVER_MAX_BATCH_SIZE:-32}
    # Passed through only when set: an empty key is refused at start-up.
    EMBED_SERVER_API_KEY:
    EMBED_SERVER_DRAIN_SECS: ${EMBED_SERVER_DRAIN_SECS:-30}
    HF_HUB_OFFLINE: ${HF_HUB_OFFLINE:-0}
    RUST_LOG: ${RUST_LOG:-info}
  volumes:
    - hf-cache:/data/hf
  healthcheck:
    test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8080/health/ready"]
    interval: ${PROMPTLAM_HEALTH_INTERVAL:-10s}
    timeout: 3s
    retries: 3
    start_period: 600s
  # SIGTERM drains in-flight requests (EMBED_SERVER_DRAIN_SECS) before the kill.
  stop_grace_period: 40s
  restart: unless-stopped

services:
  embed-server:
    <<: *server
    ports:
      - "127.0.0.1:${EMBED_SERVER_PORT:-8080}:8080"

  # N replicas (--scale embed-replica=N), each on a free localhost port
  # (`docker compose port --index K embed-replica 8080` tells which).
  embed-replica:
    <<: *server
    profiles: ["replicas"]
    ports:
      - "127.0.0.1::8080"

  # The trainer beside the replicas; PROMPTLAM_WORK (default ./work beside
  # this file) is mounted at /data/work, its working directory, so datasets
  # are named relative to that folder.
  trainer:
    image: promptlam/trainer:latest
    profiles: ["replicas"]
    working_dir: /data/work
    volumes:
      - ${PROMPTLAM_WORK:-./work}:/data/work

  embed-server-cuda:
    <<: *server
    profiles: ["gpu"]
    image: promptlam/embed-server:cuda
    environment:
      <<: *server-env
      EMBED_SERVER_MODEL: ${EMBED_SERVER_MODEL:-allenai/Molmo-7B-D-0924}
      EMBED_SERVER_DTYPE: ${EMBED_SERVER_DTYPE:-bf16}
      EMBED_SERVER_DEVICE: cuda
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8080/health/ready"]
      interval: ${PROMPTLAM_HEALTH_INTERVAL:-10s}
      timeout: 3s
      retries: 3
      start_period: 1200s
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
