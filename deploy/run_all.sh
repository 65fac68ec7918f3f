#!/usr/bin/env bash
# The main job: set up .venv if needed, start the stack as separate processes
# (router, world service, planner, arbiter, LLM workers), drive the default
# route set with `lead eval`, print the results table, and leave results,
# plots and a Foxglove recording per route on disk. Every process it started
# is stopped on exit, on error and on Ctrl-C.
#
# usage: deploy/run_all.sh [options]
#   --agent A        lead (default: planner, arbiter, LLM workers), ad (planner and
#                    arbiter --no-llm) or expert (the privileged rule-based driver)
#   --routes FILE    route file (default routes/demo.yaml: the paper's case study
#                    and two urban routes, a few minutes)
#   --workers N      LLM workers started here (default 2; 0 with --connect when
#                    the workers run elsewhere)
#   --backend B      worker backend: rule (default, offline) or openai
#   --base-url URL   OpenAI-compatible server for --backend openai
#   --model NAME     model name for --backend openai
#   --realtime       tick at wall-clock 20 Hz instead of lockstep
#   --connect EP     join the router at EP (e.g. tcp/10.0.0.5:7447) instead of
#                    starting one here
#   --zenoh-config F zenoh config (json5) of every session started here, e.g. a
#                    user and password for a router with accounts (not used by
#                    a router started here)
#   --checkpoint PT  planner weights (default: the shipped checkpoint)
#   --out DIR        results folder (default runs/run_all-<time>)
#   --no-record      no MCAP recordings
# Environment (flags win): LEAD_AGENT, LEAD_ROUTES, LEAD_WORKERS, LEAD_OUT,
# LEAD_PORT (router port on 127.0.0.1, default a free one); LEAD_PYTHON runs
# that interpreter as it is instead of setting up .venv.
set -euo pipefail

AGENT="${LEAD_AGENT:-lead}"
ROUTES="${LEAD_ROUTES:-routes/demo.yaml}"
WORKERS="${LEAD_WORKERS:-2}"
OUT="${LEAD_OUT:-}"
BACKEND=rule
BASE_URL=""
MODEL=""
REALTIME=0
CONNECT=""
CHECKPOINT=""
ZENOH_CONFIG=""
RECORD=1

usage() { sed -n '2,/^set -euo/p' "${BASH_SOURCE[0]}" | sed '$d; s/^# \{0,1\}//'; }
need() { [ "$#" -ge 2 ] && [ -n "$2" ] || { echo "run_all: $1 needs a value" >&2; exit 2; }; }
while [ "$#" -gt 0 ]; do
  case "$1" in
    --agent) need "$@"; AGENT="$2"; shift 2 ;;
    --routes) need "$@"; ROUTES="$2"; shift 2 ;;
    --workers) need "$@"; WORKERS="$2"; shift 2 ;;
    --backend) need "$@"; BACKEND="$2"; shift 2 ;;
    --base-url) need "$@"; BASE_URL="$2"; shift 2 ;;
    --model) need "$@"; MODEL="$2"; shift 2 ;;
    --realtime) REALTIME=1; shift ;;
    --connect) need "$@"; CONNECT="$2"; shift 2 ;;
    --checkpoint) need "$@"; CHECKPOINT="$2"; shift 2 ;;
    --zenoh-config) need "$@"; ZENOH_CONFIG="$2"; shift 2 ;;
    --out) need "$@"; OUT="$2"; shift 2 ;;
    --no-record) RECORD=0; shift ;;
    -h|--help) usage; exit 0 ;;
    *) echo "run_all: unknown option '$1' (see --help)" >&2; exit 2 ;;
  esac
done
case "$AGENT" in
  expert|ad|lead) ;;
  *) echo "run_all: --agent must be expert, ad or lead (not '$AGENT')" >&2; exit 2 ;;
esac
case "$BACKEND" in
  rule) ;;
  openai) [ -n "$BASE_URL" ] && [ -n "$MODEL" ] || {
    echo "run_all: --backend openai needs --base-url and --model" >&2; exit 2; } ;;
  *) echo "run_all: --backend must be rule or openai (not '$BACKEND')" >&2; exit 2 ;;
esac
[[ "$WORKERS" =~ ^[0-9]+$ ]] || { echo "run_all: --workers takes a number" >&2; exit 2; }
if [ "$AGENT" = lead ] && [ "$WORKERS" -eq 0 ] && [ -z "$CONNECT" ]; then
  echo "run_all: --agent lead needs workers: --workers N, or --connect to a router that has some" >&2
  exit 2
fi

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
if [ -n "${LEAD_PYTHON:-}" ]; then
  PY="$LEAD_PYTHON"
else
  source "$ROOT/deploy/_venv.sh"
  lead_ensure_venv
  PY="$VENV/bin/python"
fi
cd "$ROOT"
[ -f "$ROUTES" ] || { echo "run_all: no route file $ROUTES" >&2; exit 2; }
[ -z "$ZENOH_CONFIG" ] || [ -f "$ZENOH_CONFIG" ] || { echo "run_all: no zenoh config $ZENOH_CONFIG" >&2; exit 2; }

OUT="${OUT:-runs/run_all-$(date +%Y%m%d-%H%M%S)}"
if [ -n "$CONNECT" ]; then
  ENDPOINT="$CONNECT"
else
  PORT="${LEAD_PORT:-$("$PY" -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')}"
  ENDPOINT="tcp/127.0.0.1:$PORT"
fi
RUN="run$$"
LOGS="$OUT/logs"
mkdir -p "$LOGS"
STARTED=$SECONDS
pids=()
names=()
eval_pid=""
# Services run in their own sessions, so that Ctrl-C reaches only this script
# and `lead eval`: the evaluation stops its route and writes its results while
# the stack still runs; then the stack is stopped here.
SETSID=()
command -v setsid >/dev/null && SETSID=(setsid)

stop() {  # stop PID...: TERM, up to 5 s grace each, then KILL
  local pid
  for pid in "$@"; do kill -TERM "$pid" 2>/dev/null || true; done
  for pid in "$@"; do
    for _ in $(seq 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
    kill -KILL "$pid" 2>/dev/null || true
  done
}

cleanup() {
  local code=$?
  trap - EXIT INT TERM
  trap '' INT  # a second Ctrl-C must not cut the stopping short
  if [ -n "$eval_pid" ] && kill -0 "$eval_pid" 2>/dev/null; then
    kill -TERM "$eval_pid" 2>/dev/null || true
    for _ in $(seq 600); do kill -0 "$eval_pid" 2>/dev/null || break; sleep 0.1; done
    kill -KILL "$eval_pid" 2>/dev/null || true
  fi
  [ "${#pids[@]}" -eq 0 ] || stop "${pids[@]}"
  wait 2>/dev/null || true
  if [ "${#pids[@]}" -gt 0 ]; then
    echo "run_all: stopped ${names[*]} ($((SECONDS - STARTED)) s in all)" >&2
  fi
  exit "$code"
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

start() {  # start NAME READY-TEXT ARGS...: run `lead ARGS` in the background, wait until it is ready
  local name="$1" ready="$2"; shift 2
  "${SETSID[@]}" "$PY" -m services.lead "$@" >"$LOGS/$name.log" 2>&1 </dev/null &
  local pid=$!
  pids+=("$pid")
  names+=("$name")
  for _ in $(seq 1200); do
    grep -q "$ready" "$LOGS/$name.log" 2>/dev/null && { echo "run_all: started $name (pid $pid)"; return 0; }
    kill -0 "$pid" 2>/dev/null || break
    sleep 0.1
  done
  echo "run_all: $name did not start; see $LOGS/$name.log" >&2
  tail -n 20 "$LOGS/$name.log" >&2 || true
  exit 1
}

session=(--connect "$ENDPOINT" --run "$RUN" --log-json)
[ -n "$ZENOH_CONFIG" ] && session+=(--config "$ZENOH_CONFIG")
planner=(planner)
[ -n "$CHECKPOINT" ] && planner+=(--checkpoint "$CHECKPOINT")
if [ -z "$CONNECT" ]; then
  start router "router ready" router --listen "$ENDPOINT"
fi
start sim "sim ready" sim "${session[@]}"
case "$AGENT" in
  expert)
    start expert "expert ready" expert "${session[@]}"
    ;;
  ad)
    start planner "planner ready" "${planner[@]}" "${session[@]}"
    start arbiter "arbiter ready" arbiter --no-llm "${session[@]}"
    ;;
  lead)
    backend=(--backend "$BACKEND")
    [ "$BACKEND" = openai ] && backend+=(--base-url "$BASE_URL" --model "$MODEL")
    for k in $(seq 0 $((WORKERS - 1))); do
      start "worker-$k" "worker ready" worker --id "$RUN-w$k" "${backend[@]}" "${session[@]}"
    done
    start planner "planner ready" "${planner[@]}" "${session[@]}"
    start arbiter "arbiter ready" arbiter "${session[@]}"
    ;;
esac

eval_args=(--join --connect "$ENDPOINT" --run "$RUN" --routes "$ROUTES" --agent "$AGENT" --out "$OUT")
[ -n "$ZENOH_CONFIG" ] && eval_args+=(--config "$ZENOH_CONFIG")
[ "$RECORD" = 1 ] && eval_args+=(--record)
[ "$REALTIME" = 1 ] && eval_args+=(--time-mode realtime)
echo "run_all: driving $ROUTES with the $AGENT stack (results in $OUT)"
# in the background, so that a signal to this script is handled at once
"$PY" -m services.lead eval "${eval_args[@]}" &
eval_pid=$!
status=0
wait "$eval_pid" || status=$?
eval_pid=""
echo
echo "run_all: results $OUT/results.json, plots $OUT/plots/, traces $OUT/traces/, logs $LOGS/"
[ "$RECORD" = 1 ] && echo "run_all: Foxglove recordings $OUT/recordings/*.mcap (layout: $OUT/recordings/foxglove-layout.json)"
echo "run_all: wall time $((SECONDS - STARTED)) s"
exit "$status"
