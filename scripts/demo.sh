#!/usr/bin/env bash
# The main job, end to end, on the release binaries. Outputs go to runs/demo/.
#
# Today it checks each part of the system: it renders the ten MetaWorld
# tasks with distractors, collects a small dataset, runs libtorch training
# steps, and starts, queries and stops the embedding server. The full pipeline (collect -> embed -> train -> evaluate) replaces
# these steps as it lands.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
BIN="$ROOT/target/release"
OUT="$ROOT/runs/demo"
mkdir -p "$OUT"
log() { printf '[demo] %s\n' "$*"; }

log "1/4 Distracting MetaWorld: all ten tasks, clean | distracted"
"$BIN/promptlam-env" render --task reach --img-size 128 --out "$OUT/frame.png"
"$BIN/promptlam-env" grid --img-size 128 --distractors procedural --out "$OUT/tasks.png"

log "2/4 collecting a small reach dataset (twin observations, HDF5)"
if [[ -f "$OUT/reach.h5" ]]; then
  log "    $OUT/reach.h5 exists; keeping it"
else
  "$BIN/promptlam-env" collect --task reach --episodes 8 --labeled 2 --img-size 64 \
    --episode-steps 100 --distractors procedural --seed 0 --out "$OUT/reach.h5"
fi

log "3/4 libtorch: device check and a training step"
"$BIN/trainer" doctor --device auto --steps 1 >"$OUT/doctor.json.tmp"
mv "$OUT/doctor.json.tmp" "$OUT/doctor.json"

log "4/4 embed-server: start, query, stop"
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

log "done: $OUT/tasks.png, $OUT/reach.h5, $OUT/doctor.json, $OUT/server-info.json"
