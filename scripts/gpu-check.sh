#!/usr/bin/env bash
# The one GPU check (scripts/gpu_check.py says what it checks).
#
#   scripts/gpu-check.sh --prepare   here: build the CUDA embed-server (make build-cuda), the
#                                    trainer, the tiny models, and pack them into
#                                    target/gpu-check/bundle.tar.xz (checked under 64 MiB)
#   scripts/gpu-check.sh             on the GPU machine (PyTorch 2.11 + CUDA 13, no cargo):
#                                    unpack the bundle and run every step on CUDA (< 10 min)
#   scripts/gpu-check.sh --dry-run   here: the same steps end to end on the CPU, from a bundle
#                                    of the CPU binaries, with a tiny stand-in for Molmo-7B
#
# The summary (summary.json, summary.md and the servers' logs) goes to $OUT
# when set, else runs/gpu-check/. On the GPU machine libtorch and the CUDA
# libraries are that machine's PyTorch install's: python3 (or $PYTHON) must
# import torch.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
WORK="$ROOT/target/gpu-check"
ARCHIVE="$WORK/bundle.tar.xz"
LIMIT_MIB=64
OUT_DIR="${OUT:-$ROOT/runs/gpu-check}"

log() { printf '[gpu-check] %s\n' "$*" >&2; }

# lay_out BUNDLE EMBED_SERVER TRAINER: the bundle folder, with the binaries
# stripped of their symbols (line tables are all the dev profile keeps).
lay_out() {
  local bundle="$1"
  "$ROOT/.venv/bin/python" "$ROOT/scripts/gpu_check.py" prepare --bundle "$bundle" \
    --embed-server "$2" --trainer "$3" --env "$ROOT/target/debug/promptlam-env"
  strip --strip-unneeded "$bundle/bin/embed-server" "$bundle/bin/trainer"
}

prepare() {
  make -C "$ROOT" --no-print-directory build build-cuda
  rm -rf "$WORK" && mkdir -p "$WORK"
  lay_out "$WORK/bundle" "$ROOT/target/cuda/debug/embed-server" "$ROOT/target/debug/trainer"
  log "compressing the bundle"
  tar -C "$WORK" -cf - bundle | xz -T0 -6 >"$ARCHIVE"
  rm -rf "$WORK/bundle"
  local size
  size=$(stat -c %s "$ARCHIVE")
  log "$ARCHIVE: $((size / 1024 / 1024)) MiB"
  if ((size > LIMIT_MIB * 1024 * 1024)); then
    log "the bundle is over the ${LIMIT_MIB} MiB that may travel to the GPU machine"
    exit 1
  fi
  log "next, on the GPU machine: scripts/gpu-check.sh (carry target/gpu-check)"
}

# The GPU machine's torch: its lib/ holds libtorch, and nvidia/cu13/lib the
# CUDA 13 libraries (cuBLAS, cuRAND, NVRTC, runtime); libcuda is the driver's.
torch_library_path() {
  "${PYTHON:-python3}" - <<'EOF'
import os, sysconfig, torch
site = sysconfig.get_paths()["purelib"]
print(":".join([os.path.join(os.path.dirname(torch.__file__), "lib"), os.path.join(site, "nvidia", "cu13", "lib")]))
EOF
}

run_bundle() {
  local bundle="$1" device="$2"
  shift 2
  mkdir -p "$OUT_DIR"
  LD_LIBRARY_PATH="$(torch_library_path)${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}" \
    "${PYTHON:-python3}" "$ROOT/scripts/gpu_check.py" run --bundle "$bundle" --device "$device" \
    --out "$OUT_DIR" "$@"
}

case "${1:-}" in
--prepare)
  prepare
  ;;
--dry-run)
  # The CPU binaries (built by `make build`), the same steps on the CPU.
  dry="$WORK/dry-run"
  rm -rf "$dry" && mkdir -p "$dry"
  lay_out "$dry/bundle" "$ROOT/target/debug/embed-server" "$ROOT/target/debug/trainer"
  PYTHON="$ROOT/.venv/bin/python" run_bundle "$dry/bundle" cpu --quick --molmo-stand-in
  ;;
"")
  [[ -f "$ARCHIVE" ]] || {
    log "$ARCHIVE is missing: run scripts/gpu-check.sh --prepare on the build machine first"
    exit 1
  }
  unpacked="$(mktemp -d)"
  trap 'rm -rf "$unpacked"' EXIT
  xz -dc "$ARCHIVE" | tar -C "$unpacked" -xf -
  run_bundle "$unpacked/bundle" cuda
  ;;
*)
  echo "usage: scripts/gpu-check.sh [--prepare | --dry-run]" >&2
  exit 2
  ;;
esac
