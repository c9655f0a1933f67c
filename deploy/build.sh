#!/usr/bin/env bash
# Build everything the compose file needs, on an engine with no registry:
#   1. the base image (deploy/build-base.sh: Debian bookworm via mmdebstrap; cached by tag),
#      or BASE=python:3.11-slim deploy/build.sh where that image is present;
#   2. the wheelhouse: cmarl's wheel and the image's two scripts (deploy/wheelhouse/cmarl),
#      and its dependencies' wheels for CPython 3.11 on manylinux x86_64 with pip's own,
#      downloaded on the host with pip (cached in deploy/wheelhouse/deps);
#   3. the image cmarl:latest (deploy/Dockerfile), installed from the wheelhouse alone: the
#      dependencies one layer, cached while they hold, cmarl's wheel and the scripts the next.
set -euo pipefail
cd "$(dirname "$0")/.."
TAG="${CMARL_IMAGE:-cmarl:latest}"
BASE="${BASE:-}"
wh=deploy/wheelhouse
# the wheels a previous build left, where they still satisfy pyproject.toml; PyPI otherwise
download() {
  python3 -m pip download --quiet --dest "$wh/deps" --find-links "$wh/deps" "$@" \
    --only-binary=:all: --python-version 3.11 --implementation cp --abi cp311 --abi abi3 \
    --abi none --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
    --platform manylinux_2_28_x86_64 --platform any -r "$wh/deps/requirements.txt" pip
}
wheelhouse() {
  mkdir -p "$wh/deps" "$wh/cmarl"
  rm -f "$wh"/cmarl/*
  python3 -m pip wheel --quiet --no-deps --wheel-dir "$wh/cmarl" .
  # plug-in games (CMARL_PLUGINS: source folders or wheels, space-separated) beside cmarl's
  for p in ${CMARL_PLUGINS:-}; do python3 -m pip wheel --quiet --no-deps --wheel-dir "$wh/cmarl" "$p"; done
  cp deploy/entrypoint.sh deploy/health.sh "$wh/cmarl/"
  # the dependencies by name, from pyproject.toml: the image's first layer, cached while they
  # hold
  python3 -c 'import tomllib; print("\n".join(tomllib.load(open("pyproject.toml", "rb"))["project"]["dependencies"]))' \
    > "$wh/deps/requirements.txt"
  download --no-index >/dev/null 2>&1 || download
}
# the base image (network and dpkg) and the wheelhouse (pip) are made side by side; each job
# runs under set -e, and both are waited for before either's failure ends the build
base_pid=
if [ -z "$BASE" ]; then
  bash deploy/build-base.sh &
  base_pid=$!
  BASE="${CMARL_BASE_TAG:-cmarl-base:bookworm}"
fi
wheelhouse &
wheels_pid=$!
wheels=0
wait "$wheels_pid" || wheels=$?
base=0
if [ -n "$base_pid" ]; then
  wait "$base_pid" || base=$?
fi
if [ "$base" -ne 0 ]; then
  echo "deploy/build.sh: the base image was not built (deploy/build-base.sh exited with $base)" >&2
  exit 1
fi
if [ "$wheels" -ne 0 ]; then
  echo "deploy/build.sh: the wheelhouse was not gathered (exit code $wheels)" >&2
  exit 1
fi
docker build --quiet -f deploy/Dockerfile --build-arg BASE="$BASE" -t "$TAG" . >/dev/null
echo "built $TAG from $BASE ($(ls "$wh"/deps/*.whl | wc -l) dependency wheels)"
