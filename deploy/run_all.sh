#!/usr/bin/env bash
# Start the stack on this host and run the default evaluation.
# Sets up .venv if missing; stops everything on exit or Ctrl-C and leaves
# no process behind. Environment:
#   LEAD_ROUTES  route file (default routes/dev.yaml)
#   LEAD_AGENT   who drives: expert (default), ad (planner + arbiter --no-llm)
#                or lead (planner + arbiter + LLM workers)
#   LEAD_WORKERS rule-based LLM workers for LEAD_AGENT=lead (default 2)
#   LEAD_OUT     results folder (default runs/run_all-<time>)
#   LEAD_PORT    router port on 127.0.0.1 (default: a free one)
set -euo pipefail
AGENT="${LEAD_AGENT:-expert}"
WORKERS="${LEAD_WORKERS:-2}"
case "$AGENT" in
  expert|ad|lead) ;;
  *) echo "LEAD_AGENT must be expert, ad or lead (not '$AGENT')" >&2; exit 2 ;;
esac
source "$(dirname "${BASH_SOURCE[0]}")/_venv.sh"
lead_ensure_venv
cd "$ROOT"

PY="$VENV/bin/python"
ROUTES="${LEAD_ROUTES:-routes/dev.yaml}"
OUT="${LEAD_OUT:-runs/run_all-$(date +%Y%m%d-%H%M%S)}"
PORT="${LEAD_PORT:-$("$PY" -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')}"
ENDPOINT="tcp/127.0.0.1:$PORT"
RUN="run$$"
LOGS="$OUT/logs"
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

start() {  # start NAME READY-TEXT ARGS...: run `lead ARGS` in the background, wait until it is ready
  local name="$1" ready="$2"; shift 2
  "$PY" -m services.lead "$@" >"$LOGS/$name.log" 2>&1 &
  pids+=("$!")
  for _ in $(seq 600); do
    grep -q "$ready" "$LOGS/$name.log" 2>/dev/null && { echo "started $name (pid $!)"; return 0; }
    kill -0 "$!" 2>/dev/null || break
    sleep 0.1
  done
  echo "$name did not start; see $LOGS/$name.log" >&2
  tail -n 20 "$LOGS/$name.log" >&2 || true
  exit 1
}

session=(--connect "$ENDPOINT" --run "$RUN" --log-json)
start router "router ready" router --listen "$ENDPOINT"
start sim "sim ready" sim "${session[@]}"
case "$AGENT" in
  expert)
    start expert "expert ready" expert "${session[@]}"
    ;;
  ad)
    start planner "planner ready" planner "${session[@]}"
    start arbiter "arbiter ready" arbiter --no-llm "${session[@]}"
    ;;
  lead)
    for k in $(seq 0 $((WORKERS - 1))); do
      start "worker-$k" "worker ready" worker --id "$RUN-w$k" --backend rule "${session[@]}"
    done
    start planner "planner ready" planner "${session[@]}"
    start arbiter "arbiter ready" arbiter "${session[@]}"
    ;;
esac

echo "driving $ROUTES with the $AGENT (results in $OUT)"
"$PY" -m services.lead eval --join --connect "$ENDPOINT" --run "$RUN" \
  --routes "$ROUTES" --agent "$AGENT" --out "$OUT"
