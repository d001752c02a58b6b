#!/usr/bin/env bash
# Build and run docker-compose.yml for real on a machine with no Docker engine running and
# no image registry (Debian 12, root, no stdin): installs docker.io + docker-compose, starts
# a private dockerd (no host firewall or forwarding changes), makes the base image with
# debootstrap, fetches the wheels on the host, builds offline, runs the emulation to the
# end and prints the coordinator's summary JSON on stdout (progress goes to stderr).
# Idempotent: reruns reuse the engine's images, the root filesystem and the wheels.
#
# Env: QNASH_CONFIG (default configs/paper-nodos.toml), QNASH_ROUNDS (default 2000; empty =
# the config's), QNASH_RUNS_DIR (MCAP folder, default ./runs), QNASH_TIMEOUT (s, default
# 900), QNASH_CACHE (default /var/cache/qnash), COMPOSE (default docker-compose).
# Exit: 0 ok, 77 this machine cannot run it (not root, no apt, engine won't start), 1 failure.
set -euo pipefail
cd "$(dirname "$0")/.."
export DEBIAN_FRONTEND=noninteractive PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_ROOT_USER_ACTION=ignore

log() { echo "docker.sh: $*" >&2; }
skip() { log "cannot run here: $*"; exit 77; }
die() { log "FAILED: $*"; exit 1; }
# Run quietly; show the output only if the command fails.
quiet() {
  local out rc=0
  out=$(mktemp)
  "$@" >"$out" 2>&1 || rc=$?
  if [ "$rc" -ne 0 ]; then tail -n 40 "$out" >&2; fi
  rm -f "$out"
  return "$rc"
}
t0=$SECONDS
lap() { log "$1 ($((SECONDS - t0)) s)"; t0=$SECONDS; }

[ "$(id -u)" -eq 0 ] || skip "needs root (installs packages, runs its own dockerd)"

COMPOSE=${COMPOSE:-docker-compose}
# 1. Engine, compose, debootstrap: only what is missing.
need=()
command -v dockerd >/dev/null || need+=(docker.io)
command -v docker >/dev/null || need+=(docker.io)
if [ "$COMPOSE" = docker-compose ] && ! command -v docker-compose >/dev/null; then need+=(docker-compose); fi
command -v debootstrap >/dev/null || need+=(debootstrap)
if [ ${#need[@]} -gt 0 ]; then
  command -v apt-get >/dev/null || skip "no apt-get to install ${need[*]}"
  # Never let a package start a system dockerd (it would change the host's firewall).
  own_policy=
  if [ ! -e /usr/sbin/policy-rc.d ]; then
    printf '#!/bin/sh\nexit 101\n' >/usr/sbin/policy-rc.d && chmod +x /usr/sbin/policy-rc.d
    own_policy=1
  fi
  rc=0
  quiet apt-get update -q || rc=$?
  [ "$rc" -ne 0 ] || quiet apt-get install -y -q --no-install-recommends "${need[@]}" || rc=$?
  [ -z "$own_policy" ] || rm -f /usr/sbin/policy-rc.d
  [ "$rc" -eq 0 ] || skip "apt-get could not install ${need[*]}"
  lap "installed ${need[*]}"
fi

# 2. A private engine. Its data (images, build cache) persists under $C so reruns are fast;
#    the lock keeps two runs from sharing one data root.
C=${QNASH_CACHE:-/var/cache/qnash}
D=$C/docker
mkdir -p "$D"
exec 9>"$C/lock"   # (closed for dockerd, so a leftover engine never holds it)
flock -w 1800 9 || die "another run holds $C/lock"
# An engine left running by a run that was killed (this script's own, by its pidfile).
if [ -s "$D/dockerd.pid" ]; then
  old=$(cat "$D/dockerd.pid")
  if [ "$(cat "/proc/$old/comm" 2>/dev/null)" = dockerd ]; then
    log "stopping the engine left by an earlier run (pid $old)"
    kill "$old"
    for _ in $(seq 60); do kill -0 "$old" 2>/dev/null || break; sleep 0.5; done
  fi
  rm -f "$D/dockerd.pid"
fi

export DOCKER_HOST=unix://$D/docker.sock COMPOSE_PROJECT_NAME=qnash-ci
dockerd_pid=
rootfs=
cleanup() {
  local rc=$?
  set +e
  if [ -n "$dockerd_pid" ]; then
    quiet $COMPOSE down -v --remove-orphans -t 5
    kill "$dockerd_pid" 2>/dev/null
    for _ in $(seq 60); do kill -0 "$dockerd_pid" 2>/dev/null || break; sleep 0.5; done
  fi
  [ -z "$rootfs" ] || rm -rf "$rootfs"
  exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

dockerd --data-root "$D/data" --exec-root "$D/exec" --pidfile "$D/dockerd.pid" \
  -H "unix://$D/docker.sock" --storage-driver overlay2 \
  --iptables=false --ip-forward=false --bridge=none >"$D/dockerd.log" 2>&1 9>&- &
dockerd_pid=$!
for _ in $(seq 120); do
  docker info >/dev/null 2>&1 && break
  if ! kill -0 "$dockerd_pid" 2>/dev/null; then
    dockerd_pid=
    tail -n 20 "$D/dockerd.log" >&2
    skip "dockerd did not start (log: $D/dockerd.log)"
  fi
  sleep 0.5
done
docker info >/dev/null 2>&1 || { tail -n 20 "$D/dockerd.log" >&2; skip "dockerd does not answer"; }
lap "engine up"

# 3. Base image without a registry: a Debian root filesystem (cached as a tarball).
BASE_IMAGE=localhost/pybase:bookworm
if ! docker image inspect "$BASE_IMAGE" >/dev/null 2>&1; then
  tarball=$C/pybase-bookworm.tar
  if [ ! -s "$tarball" ]; then
    rootfs=$(mktemp -d "$C/rootfs.XXXXXX")
    quiet debootstrap --variant=minbase --include=python3,python3-venv bookworm "$rootfs" \
      || die "debootstrap"
    rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/*
    tar -C "$rootfs" -cf "$tarball.tmp" . && mv "$tarball.tmp" "$tarball"
    rm -rf "$rootfs"
    rootfs=
  fi
  quiet docker import --change 'CMD ["python3"]' \
    --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    "$tarball" "$BASE_IMAGE" || die "docker import"
  lap "base image $BASE_IMAGE"
fi

# 4. Wheels for the image's Python (CPython 3.11, glibc 2.36 = bookworm), fetched on the
#    host: pip inside the build cannot reach PyPI. The build backend is included so that
#    `pip install --no-index .` can build the project.
req=$(mktemp)
python3 - >"$req" <<'PY'
import tomllib
p = tomllib.load(open("pyproject.toml", "rb"))
print("\n".join(p["build-system"]["requires"] + ["wheel"] + p["project"]["dependencies"]))
PY
if ! cmp -s "$req" wheels/requirements.txt; then
  platforms=(--platform manylinux2014_x86_64)   # pip adds manylinux2010/1 itself
  for m in $(seq 18 36); do platforms+=(--platform "manylinux_2_${m}_x86_64"); done
  quiet python3 -m pip download -d wheels --only-binary=:all: --implementation cp \
    --python-version 3.11 --abi cp311 "${platforms[@]}" -r "$req" || die "pip download"
  cp "$req" wheels/requirements.txt
  lap "wheels downloaded"
fi
rm -f "$req"

# 5. Offline build.
export BASE_IMAGE PIP_ARGS="--no-index --find-links /app/wheels"
quiet $COMPOSE build -q coordinator || die "$COMPOSE build"
quiet docker image prune -f   # images superseded by this build
lap "image built"

# 6. Run to completion.
export QNASH_CONFIG=${QNASH_CONFIG:-configs/paper-nodos.toml} QNASH_ROUNDS=${QNASH_ROUNDS-2000}
mkdir -p "${QNASH_RUNS_DIR:-runs}"
QNASH_RUNS_DIR=$(realpath "${QNASH_RUNS_DIR:-runs}")
QNASH_MCAP_NAME=compose-$(date -u +%Y%m%dT%H%M%SZ)
export QNASH_RUNS_DIR QNASH_MCAP_NAME
quiet $COMPOSE down -v --remove-orphans -t 5   # containers of a run that was killed
quiet $COMPOSE up -d --no-build || die "$COMPOSE up"
ids=$($COMPOSE ps -a -q)
[ "$(wc -w <<<"$ids")" -eq 7 ] || die "expected 7 containers, got: $ids"
if ! timeout "${QNASH_TIMEOUT:-900}" docker wait $ids >/dev/null; then
  $COMPOSE logs --no-color --tail=30 >&2 || true
  die "not finished after ${QNASH_TIMEOUT:-900} s"
fi
$COMPOSE logs --no-color --timestamps >"$QNASH_RUNS_DIR/$QNASH_MCAP_NAME.log" 2>&1 || true
bad=$(docker inspect -f '{{.Name}} {{.State.ExitCode}}' $ids | awk '$2 != 0')
if [ -n "$bad" ]; then
  $COMPOSE logs --no-color --tail=30 >&2 || true
  die "containers failed: $(echo $bad)"
fi
lap "7 containers ran $QNASH_CONFIG (rounds: ${QNASH_ROUNDS:-config}) and exited 0"

coord=$($COMPOSE ps -a -q coordinator)
mcap=$QNASH_RUNS_DIR/$QNASH_MCAP_NAME.mcap
[ -s "$mcap" ] || die "no $mcap"
summary=$(docker logs "$coord" 2>/dev/null | tail -n 1)
[ -n "$summary" ] || die "the coordinator printed no summary"
log "MCAP: $mcap (container logs: ${mcap%.mcap}.log)"
echo "$summary"
