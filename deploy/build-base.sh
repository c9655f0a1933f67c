#!/usr/bin/env bash
# Build the base image cmarl's images start from, on a Docker engine with no registry access.
#
#   deploy/build-base.sh            -> image cmarl-base:bookworm (cached: skipped if present)
#
# The base is a minimal Debian bookworm (python3 3.11, ca-certificates) made with
# mmdebstrap from Debian's package mirror into a tarball, then `docker import`ed. mmdebstrap
# fetches the packages in parallel and installs them with apt: 38 s here with the import,
# against debootstrap's 50 s. Where a registry is reachable, skip this and build with
# --build-arg BASE=python:3.11-slim instead.
set -euo pipefail
TAG="${CMARL_BASE_TAG:-cmarl-base:bookworm}"
MIRROR="${DEBIAN_MIRROR:-http://deb.debian.org/debian}"
SUITE=bookworm

if docker image inspect "$TAG" >/dev/null 2>&1; then
  echo "base image $TAG is present: nothing to do"
  exit 0
fi
if ! command -v mmdebstrap >/dev/null 2>&1; then
  echo "installing mmdebstrap (Debian package)"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq mmdebstrap >/dev/null
fi
work=$(mktemp -d /tmp/cmarl-rootfs.XXXXXX)
cleanup() { rm -rf "$work"; }
trap cleanup EXIT
echo "mmdebstrap $SUITE from $MIRROR"
# no docs, man pages or locales (dpkg leaves them out); mmdebstrap removes apt's lists and cache
mmdebstrap --variant=minbase --include=python3,ca-certificates \
  --dpkgopt='path-exclude=/usr/share/doc/*' --dpkgopt='path-exclude=/usr/share/man/*' \
  --dpkgopt='path-exclude=/usr/share/locale/*' \
  "$SUITE" "$work/rootfs.tar" "$MIRROR" >"$work/mmdebstrap.log" 2>&1 || {
  tail -n 30 "$work/mmdebstrap.log" >&2
  echo "mmdebstrap failed" >&2
  exit 1
}
docker import --change 'ENV LANG=C.UTF-8' --change 'CMD ["/bin/bash"]' "$work/rootfs.tar" \
  "$TAG" >/dev/null
echo "built $TAG: $(docker image inspect -f '{{.Size}}' "$TAG" | awk '{printf "%.0f MB", $1/1e6}')"
