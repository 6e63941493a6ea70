#!/usr/bin/env bash
# Builds the project's Docker images from binaries built on this machine,
# without a container registry:
#
#   promptlam/base:bookworm      Debian bookworm by debootstrap, `docker import`ed
#   promptlam/embed-server:cpu   docker/Dockerfile          (embed-server)
#   promptlam/trainer:latest     docker/Dockerfile.trainer  (trainer, with libtorch's CPU libraries)
#   promptlam/embed-server:cuda  docker/Dockerfile.cuda     (with --cuda, from `make build-cuda`)
#
# Usage: scripts/docker-images.sh BIN_DIR          (BIN_DIR: target/release or target/debug)
#        scripts/docker-images.sh --cuda BIN_DIR   (BIN_DIR: target/cuda/debug)
#
# The base is made once and reused while its package list is unchanged (a
# label on the image holds it); the other images only copy files, so they
# build in seconds. With a registry, build the same Dockerfiles on public
# bases instead: DOCKER_BASE=debian:bookworm-slim (and for the CUDA image
# DOCKER_CUDA_BASE=nvidia/cuda:13.0.2-runtime-ubuntu24.04).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
BASE_TAG=promptlam/base:bookworm
# What the binaries need from Debian at run time (the Dockerfiles install the
# ones a public base lacks): curl for the healthcheck, HDF5 for the trainer's
# datasets (libtorch brings its own libgomp).
BASE_PACKAGES="ca-certificates curl libhdf5-103-1"
MIRROR="${DEBIAN_MIRROR:-http://deb.debian.org/debian}"
WORK="$ROOT/target/docker"

log() { printf '[docker-images] %s\n' "$*"; }

cuda=0
if [[ "${1:-}" == "--cuda" ]]; then
  cuda=1
  shift
fi
BIN_DIR="$(cd "${1:?usage: scripts/docker-images.sh [--cuda] BIN_DIR}" && pwd)"

# The base image: debootstrap's minimal Debian plus BASE_PACKAGES, without
# apt's lists, caches, docs and locales.
ensure_base() {
  local spec="bookworm minbase $BASE_PACKAGES"
  if [[ -n "${DOCKER_BASE:-}" ]]; then return; fi
  if [[ "$(docker image inspect -f '{{index .Config.Labels "promptlam.base"}}' "$BASE_TAG" 2>/dev/null)" == "$spec" ]]; then
    return
  fi
  command -v debootstrap >/dev/null || {
    echo "docker-images: debootstrap is missing; run make setup (or apt-get install debootstrap)" >&2
    exit 1
  }
  log "making $BASE_TAG with debootstrap (once; a few minutes)"
  local rootfs="$WORK/rootfs"
  rm -rf "$rootfs"
  mkdir -p "$WORK"
  debootstrap --variant=minbase --include="${BASE_PACKAGES// /,}" bookworm "$rootfs" "$MIRROR" >"$WORK/debootstrap.log" 2>&1 || {
    tail -n 20 "$WORK/debootstrap.log" >&2
    exit 1
  }
  rm -rf "$rootfs"/var/lib/apt/lists/* "$rootfs"/var/cache/apt/* "$rootfs"/usr/share/doc/* \
    "$rootfs"/usr/share/man/* "$rootfs"/usr/share/locale/* "$rootfs"/var/log/*
  tar -C "$rootfs" --numeric-owner -c . | docker import \
    --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'CMD ["bash"]' \
    --change "LABEL promptlam.base=\"$spec\"" \
    - "$BASE_TAG" >/dev/null
  rm -rf "$rootfs"
  # An earlier base, now untagged.
  docker image prune -f --filter label=promptlam.base >/dev/null
}

# The shared libraries BINARY loads from the project's folders (.deps, .venv),
# which the image must carry; the rest come from Debian's packages (and
# libcuda from the NVIDIA container toolkit). The CUDA build's libraries are
# torch's, found through LD_LIBRARY_PATH as on a GPU machine.
project_libs() {
  local cuda_libs
  cuda_libs="$("$ROOT/.venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')/nvidia/cu13/lib"
  LD_LIBRARY_PATH="$cuda_libs" ldd "$1" | awk '$2 == "=>" && $3 ~ /^\// { print $3 }' | while read -r lib; do
    case "$(realpath "$lib")" in
    "$(realpath "$ROOT/.deps")"/* | "$(realpath "$ROOT/.venv")"/*) echo "$lib" ;;
    esac
  done
}

# build IMAGE DOCKERFILE BINARY BASE_ARG: a context folder holding BINARY and
# its project libraries under lib/, then `docker build`.
build() {
  local image="$1" dockerfile="$2" binary="$3" base="$4"
  local context="$WORK/context-${image//[\/:]/-}"
  [[ -x "$binary" ]] || {
    echo "docker-images: $binary is missing; build it first (make build-release)" >&2
    exit 1
  }
  rm -rf "$context" && mkdir -p "$context/lib"
  cp "$binary" "$context/"
  local lib
  for lib in $(project_libs "$binary"); do cp -L "$lib" "$context/lib/"; done
  cp "$ROOT/$dockerfile" "$context/Dockerfile"
  log "building $image"
  docker build -q --build-arg "BASE=$base" -t "$image" "$context" >/dev/null
}

ensure_base
if ((cuda)); then
  build promptlam/embed-server:cuda docker/Dockerfile.cuda "$BIN_DIR/embed-server" \
    "${DOCKER_CUDA_BASE:-${DOCKER_BASE:-$BASE_TAG}}"
else
  build promptlam/embed-server:cpu docker/Dockerfile "$BIN_DIR/embed-server" "${DOCKER_BASE:-$BASE_TAG}"
  build promptlam/trainer:latest docker/Dockerfile.trainer "$BIN_DIR/trainer" "${DOCKER_BASE:-$BASE_TAG}"
fi
docker image ls --format '{{.Repository}}:{{.Tag}} {{.Size}}' | grep '^promptlam/' | sed 's/^/[docker-images] /'
