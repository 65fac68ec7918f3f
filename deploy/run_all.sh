#!/usr/bin/env bash
# Start the stack on this host and run the default evaluation.
# Sets up .venv if missing; stops everything on exit or Ctrl-C.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/_venv.sh"
lead_ensure_venv
cd "$ROOT"

LEAD="$VENV/bin/lead"
ROUTER="${LEAD_ROUTER:-tcp/127.0.0.1:7447}"
LOGS="${LEAD_LOGS:-$ROOT/runs/logs}"
mkdir -p "$LOGS"
pids=()

cleanup() {
  trap - EXIT INT TERM
  for pid in "${pids[@]}"; do kill -TERM "$pid" 2>/dev/null || true; done
  for pid in "${pids[@]}"; do
    for _ in $(seq 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
    kill -KILL "$pid" 2>/dev/null || true
  done
  wait 2>/dev/null || true
}
trap cleanup EXIT
trap 'exit 130' INT TERM

start() {  # start NAME ARGS...: run `lead ARGS` in the background, log to $LOGS/NAME.log
  local name="$1"; shift
  "$LEAD" "$@" >"$LOGS/$name.log" 2>&1 &
  pids+=("$!")
  echo "started $name (pid $!, log $LOGS/$name.log)"
}

start router router --listen "$ROUTER"
for _ in $(seq 100); do grep -q "router ready" "$LOGS/router.log" 2>/dev/null && break; sleep 0.1; done
grep -q "router ready" "$LOGS/router.log" || { echo "router did not start; see $LOGS/router.log" >&2; exit 1; }

echo "router listening on $ROUTER; press Ctrl-C to stop"
wait "${pids[0]}"
