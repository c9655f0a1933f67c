#!/usr/bin/env bash
# A bounded chaos run: start the compose experiment, then kill one agent container, add one,
# restart one, printing the live agents and the multiplier spread after each; stop by itself.
#   deploy/chaos.sh                 (CMARL_STEPS, CMARL_AGENTS, CMARL_SEED, CMARL_PRESET honoured)
# Needs the images (deploy/build.sh). Leaves no containers: `down` runs on every exit path.
set -euo pipefail
cd "$(dirname "$0")"
if docker compose version >/dev/null 2>&1; then DC=(docker compose); else DC=(docker-compose); fi
export CMARL_RUN="chaos-$(date +%Y%m%d-%H%M%S)"
export CMARL_STEPS="${CMARL_STEPS:-40000}" CMARL_AGENTS="${CMARL_AGENTS:-5}"
export CMARL_ROUTER_PORT="${CMARL_ROUTER_PORT:-17448}"
export CMARL_RUNS_DIR="${CMARL_RUNS_DIR:-$PWD/runs}"
mkdir -p "$CMARL_RUNS_DIR"
P=(-p cmarl-chaos -f compose.yaml)
LIMIT=${CHAOS_LIMIT_S:-600}
START=$(date +%s)
down() { "${DC[@]}" "${P[@]}" down --remove-orphans >/dev/null 2>&1 || true; }
trap down EXIT

elapsed() { echo $(( $(date +%s) - START )); }
status() { "${DC[@]}" "${P[@]}" exec -T router /bin/sh /usr/local/bin/cmarl-entrypoint status 2>/dev/null; }
round() { status | sed -n 's/^run [^:]*: round \([0-9-]*\) of.*/\1/p'; }
wait_round() {  # wait_round R: until the recorder's round reaches R (bounded by LIMIT)
  while :; do
    r=$(round || true)
    [ -n "$r" ] && [ "$r" -ge "$1" ] && return 0
    [ "$(elapsed)" -lt "$LIMIT" ] || { echo "chaos: time limit reached waiting for round $1"; exit 1; }
    sleep 1
  done
}
agents() { "${DC[@]}" "${P[@]}" ps -q agent; }
agent_id() { docker exec "$1" cat /var/lib/cmarl/id 2>/dev/null || echo "?"; }
show() { echo "--- $1 (t=$(elapsed)s)"; status | grep -E "^run|lambda spread|^  agent" || true; }

echo "chaos: run $CMARL_RUN, $CMARL_AGENTS agents, $CMARL_STEPS rounds -> $CMARL_RUNS_DIR/$CMARL_RUN"
"${DC[@]}" "${P[@]}" up -d --scale agent="$CMARL_AGENTS" >/dev/null 2>&1 \
  || { echo "chaos: compose up failed (images built? deploy/build.sh)"; exit 1; }
wait_round 1000
show "running"

victim=$(agents | sed -n 1p)
echo "chaos: docker kill agent container ${victim:0:12} (agent $(agent_id "$victim"))"
docker kill "$victim" >/dev/null
docker rm "$victim" >/dev/null
now=$(round); wait_round $((now + 300))
show "after the kill"

echo "chaos: add one: up --scale agent=$CMARL_AGENTS (a new container in the freed slot), then +1"
scale() {  # the other services are up already: --no-deps, or compose waits on their health again
  "${DC[@]}" "${P[@]}" up -d --no-deps --no-recreate --scale agent="$1" agent >/dev/null 2>&1 \
    || { echo "chaos: compose could not scale the agents to $1"; exit 1; }
}
scale "$CMARL_AGENTS"
scale "$((CMARL_AGENTS + 1))"
now=$(round); wait_round $((now + 500))
show "after the add"

target=$(agents | sed -n '$p')
echo "chaos: docker restart agent container ${target:0:12} (agent $(agent_id "$target")): it resumes from its checkpoint"
docker restart "$target" >/dev/null
now=$(round); wait_round $((now + 500))
show "after the restart"

rec=$("${DC[@]}" "${P[@]}" ps -q recorder)
left=$(( LIMIT - $(elapsed) ))
echo "chaos: waiting for the run to end (at most ${left}s)"
timeout "$left" docker wait "$rec" >/dev/null || { echo "chaos: the run did not end in time"; exit 1; }
python3 - "$CMARL_RUNS_DIR/$CMARL_RUN/summary.json" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
print(f"--- done: {s['steps']} rounds, live {s['live_agents']}, J = {s['J']:.6g}, "
      f"G - b = {s['G_minus_b'][0]:+.5f}, lambda spread {s['lambda_spread']:.3e}")
for e in s["events"]:
    print(f"    round {e['round']}: agent {e['agent']} {e['event']} ({e['reason']})")
PY
