#!/usr/bin/env bash
# Build the stack's base images from Debian's packages alone, for machines that reach no container registry.
#   docker/build-local-bases.sh            # build what is missing or out of date (each image once per machine)
#   docker/build-local-bases.sh --rebuild  # build all three again
# Then build and run the stack on them:  docker compose --env-file docker/local.env up --build
# Images: inclet-local/debian:bookworm (debootstrap --variant=minbase), inclet-local/python:3.11-slim (Debian's
# Python 3.11 in a venv on PATH, like python:3.11-slim) and inclet-local/redis:7 (Debian's redis-server).
# It also puts the torch CPU wheel that pip finds on this machine (PIP_FIND_LINKS) into docker/wheels/, so
# image builds install torch without the CPU wheel index. Needs root (debootstrap) and a running Docker engine.
set -euo pipefail
cd "$(dirname "$0")"

SUITE=${DEBIAN_SUITE:-bookworm}
MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
DOCKER=${DOCKER:-docker}
REBUILD=0
case "${1:-}" in
  "") ;;
  --rebuild) REBUILD=1 ;;
  *) echo "usage: $0 [--rebuild]" >&2; exit 2 ;;
esac

work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

# An image is rebuilt when its inputs change: each carries their digest as the label inclet.inputs.
digest() { cat "$@" 2>/dev/null | sha256sum | cut -c1-16; }
stale() {
  [ "$REBUILD" = 1 ] && return 0
  [ "$("$DOCKER" image inspect -f '{{ index .Config.Labels "inclet.inputs" }}' "$1" 2>/dev/null)" != "$2" ]
}

DEBIAN=inclet-local/debian:$SUITE
debian_inputs=$(echo "$SUITE $MIRROR" | digest)
if stale "$DEBIAN" "$debian_inputs"; then
  command -v debootstrap >/dev/null || { echo "debootstrap is not installed (apt-get install debootstrap)" >&2; exit 1; }
  debootstrap --variant=minbase "$SUITE" "$work/rootfs" "$MIRROR" >"$work/debootstrap.log" \
    || { tail -20 "$work/debootstrap.log" >&2; exit 1; }
  cat >"$work/rootfs/etc/apt/sources.list" <<SOURCES
deb $MIRROR $SUITE main
deb $MIRROR $SUITE-updates main
deb ${MIRROR%/debian}/debian-security $SUITE-security main
SOURCES
  # What a container never needs: downloaded .debs, package lists, docs, translations.
  rm -rf "$work"/rootfs/var/cache/apt/archives/*.deb "$work"/rootfs/var/cache/apt/*.bin \
    "$work"/rootfs/var/lib/apt/lists/* "$work"/rootfs/usr/share/doc/* "$work"/rootfs/usr/share/man/* \
    "$work"/rootfs/usr/share/locale/*
  tar -C "$work/rootfs" -c . | "$DOCKER" import --change 'CMD ["bash"]' \
    --change "LABEL inclet.inputs=$debian_inputs" - "$DEBIAN" >/dev/null
  rm -rf "$work/rootfs"
  echo "built $DEBIAN"
fi

# The certificate authorities this machine adds to Debian's (a TLS-inspecting proxy's, say): containers need them
# to reach the package registries the host reaches, so they are part of the Python image's inputs.
CAS=/usr/local/share/ca-certificates
build() {  # build IMAGE DOCKERFILE: the context is the Dockerfile (and, for Python, the authorities)
  local image=$1 context=$work/$2 inputs
  mkdir -p "$context/ca-certificates"
  cp "$2" "$context/Dockerfile"
  if [ "$2" = python.Dockerfile ]; then cp "$CAS"/*.crt "$context/ca-certificates/" 2>/dev/null || true; fi
  inputs=$(cd "$context" && find . -type f | sort | xargs cat | { cat; echo "$debian_inputs"; } | digest)
  if stale "$image" "$inputs"; then
    "$DOCKER" build -q --build-arg "DEBIAN_IMAGE=$DEBIAN" --label "inclet.inputs=$inputs" -t "$image" "$context" >/dev/null
    echo "built $image"
  fi
}
build inclet-local/python:3.11-slim python.Dockerfile
build inclet-local/redis:7 redis.Dockerfile

# The torch CPU wheel (the Makefile's pin), from wherever this machine's pip finds a "+cpu" build: a wheel
# folder (PIP_FIND_LINKS) or an index that has one. PyPI has none, so this never fetches the CUDA build.
if ! ls wheels/torch-2.13.0+cpu-cp311-*.whl >/dev/null 2>&1; then
  python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.11 \
    --platform "manylinux_2_28_$(uname -m)" -d wheels "torch==2.13.0+cpu" \
    || { echo "no torch 2.13.0+cpu wheel found for docker/wheels/ (set PIP_FIND_LINKS or PIP_EXTRA_INDEX_URL)" >&2; exit 1; }
  echo "torch CPU wheel in docker/wheels/"
fi
