#!/usr/bin/env bash
# Run a command (the test suite) with what the tests need up: Redis on 127.0.0.1:6379, Debian's docker-compose
# (validates docker-compose.yml), a Docker engine and debootstrap (the stack test builds images from Debian's
# packages), chromium and Mesa (the pages' browser tests; offscreen rendering). What is missing is installed from
# Debian's packages; what this script starts, it stops.
# Without root it cannot install or start an engine: it names what to start, in one line, and exits.
set -euo pipefail

started=()
cleanup() {
  for what in "${started[@]}"; do
    case "$what" in
      redis) redis-cli -h 127.0.0.1 -p 6379 shutdown nosave >/dev/null 2>&1 || true ;;
      dockerd) kill "$dockerd_pid" 2>/dev/null; wait "$dockerd_pid" 2>/dev/null || true ;;
    esac
  done
}
trap cleanup EXIT

need_root() {
  if [ "$(id -u)" != 0 ]; then
    echo "make test needs $1; as root it installs and starts it itself. Start it, then run make test again." >&2
    exit 2
  fi
}

missing=()
command -v redis-server >/dev/null 2>&1 || missing+=(redis-server)
command -v docker-compose >/dev/null 2>&1 || missing+=(docker-compose)
command -v dockerd >/dev/null 2>&1 || missing+=(docker.io)
command -v debootstrap >/dev/null 2>&1 || missing+=(debootstrap)
# The pages' browser tests drive chromium; MuJoCo renders episodes offscreen with Mesa.
command -v chromium >/dev/null 2>&1 || missing+=(chromium)
for package in libosmesa6 libegl1 libegl-mesa0 libgl1-mesa-dri; do
  dpkg -s "$package" >/dev/null 2>&1 || missing+=("$package")
done
if [ ${#missing[@]} -gt 0 ]; then
  need_root "Debian's ${missing[*]} (apt-get install ${missing[*]})"
  echo "installing ${missing[*]} from Debian's packages"
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
fi

if ! redis-cli -h 127.0.0.1 -p 6379 ping >/dev/null 2>&1; then
  echo "Redis not answering on 127.0.0.1:6379; starting one"
  redis-server --daemonize yes --bind 127.0.0.1 --port 6379 --save "" --appendonly no
  started+=(redis)
  for _ in $(seq 50); do redis-cli -h 127.0.0.1 -p 6379 ping >/dev/null 2>&1 && break; sleep 0.1; done
fi

if ! docker info >/dev/null 2>&1; then
  need_root "a Docker engine (dockerd)"
  echo "starting dockerd"
  dockerd_log="${TMPDIR:-/tmp}/inclet-test-dockerd.log"
  dockerd >"$dockerd_log" 2>&1 &
  dockerd_pid=$!
  started+=(dockerd)
  for _ in $(seq 60); do docker info >/dev/null 2>&1 && break; sleep 0.5; done
  docker info >/dev/null 2>&1 || { echo "dockerd did not start:"; tail -20 "$dockerd_log"; }
fi

export INCLET_STACK_REQUIRE_COMPOSE=1
"$@"
