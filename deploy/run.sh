#!/usr/bin/env bash
# Run the compose experiment in the foreground and exit with the recorder's exit code:
#   deploy/run.sh [--scale agent=N] [other `compose up` flags]        (CMARL_* honoured)
# Every role ends with the run (the router too), so `up` returns by itself; `up` itself
# returns 0 whatever its containers did, so the code is read from the recorder's container.
# Agent containers may be killed and added meanwhile (--exit-code-from would end the stack at
# the first container that stops). Needs the images (deploy/build.sh).
set -uo pipefail
cd "$(dirname "$0")"
if docker compose version >/dev/null 2>&1; then DC=(docker compose); else DC=(docker-compose); fi
files=(-f compose.yaml)
[ "${CMARL_SECURE:-0}" = 1 ] && files+=(-f compose.secure.yaml)
"${DC[@]}" "${files[@]}" up "$@"
up=$?
rec=$("${DC[@]}" "${files[@]}" ps -a -q recorder)  # -a: it has exited by now
if [ -z "$rec" ]; then
  echo "deploy/run.sh: no recorder container (compose up exited with $up)" >&2
  exit 1
fi
code=$(docker inspect -f '{{.State.ExitCode}}' "$rec")
echo "deploy/run.sh: the recorder exited with $code"
exit "$code"
