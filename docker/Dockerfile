# embed-server, CPU. Built by `make docker` (scripts/docker-images.sh) from
# the binary built on the host: the build context holds `embed-server` and
# lib/ (the project libraries it loads; none for this build). No compiler and
# no registry are needed. BASE is promptlam/base:bookworm (Debian by
# debootstrap, made by that script) or, with a registry, a public Debian
# bookworm base: `make docker DOCKER_BASE=debian:bookworm-slim`.
ARG BASE=promptlam/base:bookworm
FROM ${BASE}
# Installed only where the base lacks them (a public base).
ARG PACKAGES="ca-certificates curl"
RUN dpkg-query -W $PACKAGES >/dev/null 2>&1 \
 || (apt-get update \
     && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends $PACKAGES \
     && rm -rf /var/lib/apt/lists/*)
COPY lib/ /usr/local/lib/promptlam/
COPY embed-server /usr/local/bin/embed-server
ENV LD_LIBRARY_PATH=/usr/local/lib/promptlam
# Fails the build, naming the library, when the base lacks one the binary needs.
RUN ! ldd /usr/local/bin/embed-server | grep 'not found'
# The hub cache volume mounts here; a new volume takes this owner.
RUN mkdir -p /data/hf && chown 10001:10001 /data/hf
USER 10001:10001
ENV HOME=/data \
    HF_HOME=/data/hf \
    EMBED_SERVER_HOST=0.0.0.0 \
    EMBED_SERVER_PORT=8080
EXPOSE 8080
HEALTHCHECK --interval=10s --timeout=3s --start-period=600s \
  CMD curl -fsS http://127.0.0.1:8080/health/ready || exit 1
ENTRYPOINT ["embed-server"]
