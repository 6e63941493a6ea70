#!/usr/bin/env bash
# The main job, end to end, on the release binaries. Outputs go to runs/demo/.
#
# Today it checks each part of the system: it renders a MetaWorld frame,
# runs libtorch training steps, and starts, queries and stops the embedding
# server. The full pipeline (collect -> embed -> train -> evaluate) replaces
# these steps as it lands.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
BIN="$ROOT/target/release"
OUT="$ROOT/runs/demo"
mkdir -p "$OUT"
log() { printf '[demo] %s\n' "$*"; }

log "1/3 rendering the reach task from the moved-back camera"
"$BIN/promptlam-env" render --task reach --img-size 128 --out "$OUT/frame.png"

log "2/3 libtorch: device check and a training step"
"$BIN/trainer" doctor --device auto --steps 1 >"$OUT/doctor.json.tmp"
mv "$OUT/doctor.json.tmp" "$OUT/doctor.json"

log "3/3 embed-server: start, query, stop"
server_log="$OUT/embed-server.log"
NO_COLOR=1 "$BIN/embed-server" --port 0 2>"$server_log" &
server_pid=$!
trap 'kill "$server_pid" 2>/dev/null || true' EXIT
url=""
for _ in $(seq 1 100); do
  url="$(grep -o 'listening on http://[0-9.:]*' "$server_log" | head -n 1 | sed 's/listening on //')" || true
  [[ -n "$url" ]] && break
  kill -0 "$server_pid" 2>/dev/null || { cat "$server_log"; exit 1; }
  sleep 0.1
done
[[ -n "$url" ]] || { log "server did not start; see $server_log"; exit 1; }
curl -fsS "$url/health/ready" >/dev/null
curl -fsS "$url/info" >"$OUT/server-info.json"
kill -TERM "$server_pid"
wait "$server_pid"
trap - EXIT

log "done: $OUT/frame.png, $OUT/doctor.json, $OUT/server-info.json"
