#!/usr/bin/env bash
# Build everything the compose file needs, on an engine with no registry:
#   1. the base image (deploy/build-base.sh: Debian bookworm via debootstrap; cached by tag),
#      or BASE=python:3.11-slim deploy/build.sh where that image is present;
#   2. the wheelhouse: cmarl's wheel and its dependencies' wheels for CPython 3.11 on
#      manylinux x86_64, downloaded on the host with pip (cached in deploy/wheelhouse);
#   3. the image cmarl:latest (deploy/Dockerfile), installed from the wheelhouse alone.
set -euo pipefail
cd "$(dirname "$0")/.."
TAG="${CMARL_IMAGE:-cmarl:latest}"
BASE="${BASE:-}"
if [ -z "$BASE" ]; then
  bash deploy/build-base.sh
  BASE="${CMARL_BASE_TAG:-cmarl-base:bookworm}"
fi
wh=deploy/wheelhouse
mkdir -p "$wh"
rm -f "$wh"/cmarl-*.whl
python3 -m pip wheel --quiet --no-deps --wheel-dir "$wh" .
python3 -m pip download --quiet --dest "$wh" --find-links "$wh" \
  --only-binary=:all: --python-version 3.11 --implementation cp --abi cp311 --abi abi3 --abi none \
  --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
  --platform manylinux_2_28_x86_64 --platform any "$wh"/cmarl-*.whl
docker build --quiet -f deploy/Dockerfile --build-arg BASE="$BASE" -t "$TAG" . >/dev/null
echo "built $TAG from $BASE ($(ls "$wh" | wc -l) wheels)"
