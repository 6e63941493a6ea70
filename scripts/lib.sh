# Shared by the scripts that serve embeddings (demo.sh, science_check.sh):
# source it after setting ROOT and BIN, and defining log().

# made_by SCRIPT DIR MARKER: the output of tests/parity/SCRIPT in DIR, made
# once (DIR/MARKER tells it is whole).
made_by() {
  local script="$1" dir="$2" marker="$3"
  if [[ ! -f "$dir/$marker" ]]; then
    log "    making tiny random-weight models in $dir"
    rm -rf "$dir.tmp"
    "$ROOT/.venv/bin/python" "$ROOT/tests/parity/$script" "$dir.tmp" >/dev/null
    rm -rf "$dir" && mv "$dir.tmp" "$dir"
  fi
}

# tiny_models DIR: the tiny random-weight test models of
# tests/parity/make_tiny_models.py (dinov2/, clip/, ...) in DIR.
tiny_models() {
  made_by make_tiny_models.py "$1" dinov2/config.json
}

# start_server MODEL LOG: starts embed-server on a free port in the
# background; sets server_url and server_pid once it is ready.
start_server() {
  local model="$1" server_log="$2"
  NO_COLOR=1 "$BIN/embed-server" --port 0 --model "$model" 2>"$server_log" &
  server_pid=$!
  server_url=""
  for _ in $(seq 1 600); do
    server_url="$(grep -o 'listening on http://[0-9.:]*' "$server_log" | head -n 1 | sed 's/listening on //')" || true
    [[ -n "$server_url" ]] && break
    kill -0 "$server_pid" 2>/dev/null || { cat "$server_log"; return 1; }
    sleep 0.1
  done
  [[ -n "$server_url" ]] || { log "server did not start; see $server_log"; return 1; }
  curl -fsS "$server_url/health/ready" >/dev/null
}

# stop_server: SIGTERM to the server start_server started, and wait for it.
stop_server() {
  kill -TERM "$server_pid" 2>/dev/null || true
  wait "$server_pid" 2>/dev/null || true
}

# json_field NAME: the string value of "NAME" in pretty JSON on stdin.
json_field() {
  sed -n "s/^  \"$1\": \"\(.*\)\",\{0,1\}$/\1/p" | head -n 1
}
