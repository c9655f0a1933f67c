#!/bin/sh
# Entry point of the cmarl image: `ROLE [extra cmarl flags]`, configured by environment:
#   CMARL_RUN      run id (key prefix cmarl/<run>/, and the folder /runs/<run>)   [compose]
#   CMARL_CONNECT  the router's endpoint                                          [tcp/router:7447]
#   CMARL_PRESET, CMARL_AGENTS, CMARL_STEPS, CMARL_SEED   the experiment  [the game's, 5, preset's, 0]
#   CMARL_SET      extra "key=value key=value" config overrides
#   /config/cmarl.toml   optional config file (mounted); /config/zenoh.json5 optional Zenoh config
#   CMARL_SECURE=1 a secure run: credentials from `cmarl secure init` mounted at /secure
#                  (deploy/compose.secure.yaml); every role a client of the router over mutual
#                  TLS with its own identity, the router enforcing the run's access control
set -eu
# the image's environment, set here rather than by Dockerfile ENV (each instruction of the
# legacy builder is a container step of seconds): cmarl's venv first, unbuffered output, and
# the file the health check reads
export PATH="/opt/cmarl/bin:$PATH" PYTHONUNBUFFERED=1 \
  CMARL_HEALTH_FILE="${CMARL_HEALTH_FILE:-/tmp/cmarl-health}"
role="${1:-agent}"
[ $# -gt 0 ] && shift
RUN="${CMARL_RUN:-compose}"
if [ "${CMARL_SECURE:-0}" = 1 ]; then
  CONNECT="${CMARL_CONNECT:-tls/router:7447}"
  case "$role" in
    topology|env|recorder|observer) export CMARL_IDENTITY="/secure/$role" ;;
    status) export CMARL_IDENTITY=/secure/observer ;;
    agent) export CMARL_IDENTITY=/secure/agents ;;  # a pool: the first free id's identity
  esac
else
  CONNECT="${CMARL_CONNECT:-tcp/router:7447}"
fi
if [ -z "${CMARL_ZENOH_CONFIG:-}" ] && [ -f /config/zenoh.json5 ]; then
  export CMARL_ZENOH_CONFIG=/config/zenoh.json5
fi
config() {
  set -- --agents "${CMARL_AGENTS:-5}" --seed "${CMARL_SEED:-0}"
  # no preset named: the game's own (tuned for cournot, wireless-tuned for wireless)
  [ -n "${CMARL_PRESET:-}" ] && set -- "$@" --preset "$CMARL_PRESET"
  [ -n "${CMARL_STEPS:-}" ] && set -- "$@" --steps "$CMARL_STEPS"
  [ -f /config/cmarl.toml ] && set -- "$@" --config /config/cmarl.toml
  for kv in ${CMARL_SET:-}; do set -- "$@" --set "$kv"; done
  cmarl config "$@" > /tmp/cmarl-config.toml
}
common="--connect $CONNECT --run $RUN --listen ${CMARL_LISTEN:-tcp/0.0.0.0:0}"
case "$role" in
  router)
    if [ "${CMARL_SECURE:-0}" = 1 ]; then
      exec cmarl router --listen "${CMARL_ROUTER_LISTEN:-tls/0.0.0.0:7447}" \
        --zenoh-config /secure/router/zenoh.json5 --run "$RUN" --exit-on-stop "$@"
    fi
    # the router ends with the run, so that `compose up` returns once every role has ended
    exec cmarl router --listen "${CMARL_ROUTER_LISTEN:-tcp/0.0.0.0:7447}" --run "$RUN" \
      --exit-on-stop "$@" ;;
  topology|env)
    config
    # the checkpoint lives in the container: a restart resumes from it, a new container starts
    exec cmarl "$role" $common --config /tmp/cmarl-config.toml \
      --checkpoint-dir /var/lib/cmarl "$@" ;;
  recorder)
    config
    exec cmarl recorder $common --config /tmp/cmarl-config.toml --out "/runs/$RUN" \
      --checkpoint-dir /var/lib/cmarl "$@" ;;
  agent)
    mkdir -p "/runs/$RUN/checkpoints"
    exec cmarl agent $common --checkpoint-dir "/runs/$RUN/checkpoints" \
      --id-file /var/lib/cmarl/id --detached "$@" ;;
  status)
    exec cmarl status --connect "$CONNECT" --run "$RUN" "$@" ;;
  *)
    exec "$role" "$@" ;;
esac
