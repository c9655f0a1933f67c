#!/usr/bin/env bash
# Build the base image cmarl's images start from, on a Docker engine with no registry access.
#
#   deploy/build-base.sh            -> image cmarl-base:bookworm (cached: skipped if present)
#
# The base is a minimal Debian bookworm (python3 3.11, python3-venv, ca-certificates) made with
# debootstrap from Debian's package mirror into a tarball, then `docker import`ed. Where a
# registry is reachable, skip this and build with --build-arg BASE=python:3.11-slim instead.
set -euo pipefail
TAG="${CMARL_BASE_TAG:-cmarl-base:bookworm}"
MIRROR="${DEBIAN_MIRROR:-http://deb.debian.org/debian}"
SUITE=bookworm

if docker image inspect "$TAG" >/dev/null 2>&1; then
  echo "base image $TAG is present: nothing to do"
  exit 0
fi
if ! command -v debootstrap >/dev/null 2>&1; then
  echo "installing debootstrap (Debian package)"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq debootstrap >/dev/null
fi
work=$(mktemp -d /tmp/cmarl-rootfs.XXXXXX)
cleanup() { rm -rf "$work"; }
trap cleanup EXIT
echo "debootstrap $SUITE from $MIRROR into $work/rootfs (a few minutes)"
debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates \
  "$SUITE" "$work/rootfs" "$MIRROR" >"$work/debootstrap.log" 2>&1 || {
  tail -n 30 "$work/debootstrap.log" >&2
  echo "debootstrap failed" >&2
  exit 1
}
# keep the image small: no apt lists, caches, docs
rm -rf "$work/rootfs/var/lib/apt/lists/"* "$work/rootfs/var/cache/apt/"*.bin \
  "$work/rootfs/usr/share/doc/"* "$work/rootfs/usr/share/man/"*
tar -C "$work/rootfs" -c . | docker import \
  --change 'ENV LANG=C.UTF-8' --change 'CMD ["/bin/bash"]' - "$TAG" >/dev/null
echo "built $TAG: $(docker image inspect -f '{{.Size}}' "$TAG" | awk '{printf "%.0f MB", $1/1e6}')"
