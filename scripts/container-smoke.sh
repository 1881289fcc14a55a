#!/usr/bin/env bash
# Build the dmil-server image and drive it from the host, end to end:
#   1. without a token the container exits at once with the server's own message;
#   2. with one it is ready within 120 s;
#   3. `dmil-sim metaworld` adapts a robot and runs a closed-loop episode through the container; a query
#      not signed with the robot's reply key is refused (the image's protected reads mode);
#   4. the robot's adapted version survives `stop` + `start` of the container (the state volume);
# then removes everything it created (containers, volume, the image tag if it built it), also on failure.
# Before all that it fails if the image is over LIMIT_MB (1400): CI (.ci/run) runs this, so an image that grows
# (a dependency added to the server extra, a removal in the Dockerfile undone) fails a submission.
#
# Uses `docker` where an engine answers, otherwise `podman` with host networking (the server then listens on
# 127.0.0.1). Where no python:3.11-slim image can be pulled, podman builds on a base image made locally with
# debootstrap (python3 and venv, no pip), which the Dockerfile supports. A local CPU torch wheel is copied into
# wheels/ when pip can find one (this machine), so the build needs no PyTorch index.
#
#   scripts/container-smoke.sh            # needs .venv (make test creates it) for dmil-sim
#   IMAGE=my/dmil:dev KEEP_IMAGE=1 scripts/container-smoke.sh
set -euo pipefail
cd "$(dirname "$0")/.."
start_s=$(date +%s)
IMAGE=${IMAGE:-localhost/dmil-server:smoke}
NAME=dmil-smoke-$$
VOLUME=dmil-smoke-state-$$
TOKEN=smoke-$(od -An -N8 -tx1 /dev/urandom | tr -d ' \n')
SIM=${SIM:-.venv/bin/dmil-sim}
OUT=$(mktemp -d)
built=0
dangling_before=

log() { printf '[container-smoke %4ds] %s\n' "$(($(date +%s) - start_s))" "$*"; }
free_port() { python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }

if command -v docker >/dev/null && docker info >/dev/null 2>&1; then
  ENGINE=docker
  BUILD=(docker build)
  RUN=(docker run)
  HTTP_PORT=8000 ZENOH_PORT=7447
  NET=(-p 127.0.0.1:8000:8000 -p 127.0.0.1:7447:7447)
else
  command -v podman >/dev/null || { echo "neither a Docker engine nor podman (apt-get install podman buildah runc uidmap fuse-overlayfs debootstrap)" >&2; exit 2; }
  ENGINE=podman
  # chroot isolation and host networking: what works on machines without a container runtime of their own
  BUILD=(podman build --isolation=chroot --network=host --format docker)
  [ -f /etc/ssl/certs/ca-certificates.crt ] && BUILD+=(-v /etc/ssl/certs/ca-certificates.crt:/etc/ssl/certs/ca-certificates.crt:ro)
  RUN=(podman run --runtime=/usr/sbin/runc --network=host --ulimit nofile=1024:1024 --ulimit nproc=1024:1024)
  HTTP_PORT=$(free_port) ZENOH_PORT=$(free_port)
  NET=(-e DMIL_HOST=127.0.0.1 -e "DMIL_PORT=$HTTP_PORT" -e "DMIL_ZENOH_LISTEN=tcp/127.0.0.1:$ZENOH_PORT")
fi

cleanup() {
  local rc=$?
  log "cleaning up"
  [ "$rc" = 0 ] || $ENGINE logs "$NAME" 2>/dev/null | tail -20 || true
  $ENGINE rm -f "$NAME" "$NAME-notoken" >/dev/null 2>&1 || true
  $ENGINE volume rm -f "$VOLUME" >/dev/null 2>&1 || true
  if [ "$built" = 1 ] && [ -z "${KEEP_IMAGE:-}" ]; then
    $ENGINE rmi -f "$IMAGE" >/dev/null 2>&1 || true
    # and the build stage's images this run left untagged (only those: the list taken before the build)
    comm -13 <(printf '%s\n' "$dangling_before") <($ENGINE images -q --filter dangling=true | sort -u) \
      | xargs -r $ENGINE rmi -f >/dev/null 2>&1 || true
  fi
  rm -rf "$OUT"
  [ "$rc" = 0 ] && log "PASSED in $(($(date +%s) - start_s)) s" || log "FAILED (exit $rc)"
  exit "$rc"
}
trap cleanup EXIT

# ---------------------------------------------------------------------------------------------- build
if ! ls wheels/torch-2.13.0*.whl >/dev/null 2>&1; then
  pip download torch==2.13.0 --no-deps -d wheels/ >/dev/null 2>&1 && log "local torch wheel copied into wheels/" \
    || log "no local torch wheel: the build takes torch from PyTorch's CPU index"
fi
base_args=()
if [ "$ENGINE" = podman ] && ! podman image exists python:3.11-slim && ! podman pull -q docker.io/library/python:3.11-slim >/dev/null 2>&1; then
  if ! podman image exists localhost/python:3.11-slim; then
    log "no python:3.11-slim to pull: making a base image with debootstrap (a few minutes)"
    rootfs=$(mktemp -d)
    debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates bookworm "$rootfs" >/dev/null
    tar -C "$rootfs" -c . | podman import - localhost/python:3.11-slim >/dev/null
    rm -rf "$rootfs"
  fi
  base_args=(--pull=never --build-arg BASE_IMAGE=localhost/python:3.11-slim)  # both stages of the Dockerfile
fi
log "building $IMAGE with $ENGINE"
dangling_before=$($ENGINE images -q --filter dangling=true | sort -u)
"${BUILD[@]}" "${base_args[@]}" -t "$IMAGE" . >"$OUT/build.log" 2>&1 || { tail -40 "$OUT/build.log"; exit 1; }
built=1
size_mb=$($ENGINE image inspect "$IMAGE" --format '{{.Size}}' | awk '{printf "%d", $1 / 1e6}')
log "image $IMAGE: ${size_mb} MB; largest layers:"
$ENGINE history --format '{{.Size}}\t{{.CreatedBy}}' "$IMAGE" | awk -F'\t' '{  # "749 MB", "507kB": in MB
  n = $1 + 0; u = toupper($1); m = u ~ /GB/ ? n * 1e3 : u ~ /MB/ ? n : u ~ /KB/ ? n / 1e3 : n / 1e6
  printf "%10.1f MB  %s\n", m, substr($2, 1, 110) }' | sort -n -r | head -4
LIMIT_MB=${LIMIT_MB:-1400}  # 1350 MB on the local debootstrap base (python:3.11-slim is smaller)
[ "$size_mb" -le "$LIMIT_MB" ] || { log "the image is over $LIMIT_MB MB: what grew? (Dockerfile, the server extra)"; exit 1; }

# ---------------------------------------------------------------------------------------------- 1. no token
log "1. without a token the container must exit at once"
set +e
timeout 60 "${RUN[@]}" --name "$NAME-notoken" "${NET[@]}" "$IMAGE" >"$OUT/notoken.log" 2>&1
rc=$?
set -e
[ "$rc" != 0 ] && [ "$rc" != 124 ] || { cat "$OUT/notoken.log"; log "it did not exit with an error (rc $rc)"; exit 1; }
grep -q "no API token" "$OUT/notoken.log" || { cat "$OUT/notoken.log"; exit 1; }
log "   exited $rc: $(grep -m1 'no API token' "$OUT/notoken.log")"

# ---------------------------------------------------------------------------------------------- 2. ready
log "2. with a token: ready within 120 s"
$ENGINE volume create "$VOLUME" >/dev/null
# (podman without systemd logs that it cannot schedule the HEALTHCHECK; step 4 runs it by hand)
"${RUN[@]}" -d --name "$NAME" "${NET[@]}" -e "DMIL_TOKEN=$TOKEN" -v "$VOLUME:/var/lib/dmil" "$IMAGE" >/dev/null \
  2>>"$OUT/engine.log"
URL=http://127.0.0.1:$HTTP_PORT
ready() { python3 -c "import urllib.request as u, sys; sys.exit(0 if u.urlopen('$URL/v2/health/ready', timeout=3).status == 200 else 1)" 2>/dev/null; }
wait_ready() {
  for _ in $(seq 120); do ready && return 0; sleep 1; done
  $ENGINE logs "$NAME" | tail -30; return 1
}
wait_ready
log "   ready: $(python3 -c "import urllib.request as u; print(u.urlopen('$URL/v2/models').read().decode()[:120])")"

# ---------------------------------------------------------------------------------------------- 3. a robot
log "3. dmil-sim metaworld adapts a robot and runs a closed-loop episode through the container"
DMIL_TOKEN=$TOKEN "$SIM" metaworld --task door-unlock-v3 --robot-id smoke-arm --model metaworld-ml45 --episodes 1 \
  --server "$URL" --zenoh "tcp/127.0.0.1:$ZENOH_PORT" --out "$OUT/sim" | tee "$OUT/sim.log"
grep -q "successes; act latency" "$OUT/sim.log"
robot() { python3 -c "import json, urllib.request as u; r = json.load(u.urlopen('$URL/robots/smoke-arm')); print(r['version'], r['state'])"; }
before=$(robot)
[ "${before%% *}" -ge 1 ] || { log "robot not adapted: $before"; exit 1; }
log "   robot smoke-arm: version and state $before"
# the image serves in the protected reads mode: a query not signed with the robot's reply key is refused
refused=$(.venv/bin/python -c "
import json, zenoh
from dmil_deploy.protocol import zenoh_config
s = zenoh.open(zenoh_config('client', connect=['tcp/127.0.0.1:$ZENOH_PORT']))
r = list(s.get('dmil/@v1/robots/smoke-arm/act', payload=bytes(4 * 39), timeout=2.0))
print(json.loads(r[0].err.payload.to_bytes())['error'] if r and r[0].err is not None else 'answered')
s.close()")
[ "$refused" = "unauthorized" ] || { log "an unsigned query got: $refused (expected unauthorized)"; exit 1; }
log "   an unsigned act query: $refused (DMIL_READS=robots)"

# ---------------------------------------------------------------------------------------------- 4. restart
log "4. the adapted version survives stop + start (the state volume)"
$ENGINE stop -t 20 "$NAME" >/dev/null 2>>"$OUT/engine.log"
$ENGINE start "$NAME" >/dev/null 2>>"$OUT/engine.log"
wait_ready
after=$(robot)
[ "$after" = "$before" ] || { log "after the restart: $after (before: $before)"; exit 1; }
log "   after the restart: version and state $after"
if [ "$ENGINE" = podman ]; then  # podman runs a HEALTHCHECK on demand (it kept it: --format docker)
  podman healthcheck run "$NAME" && log "   HEALTHCHECK: healthy" || { log "HEALTHCHECK failed"; exit 1; }
else
  log "   HEALTHCHECK: $(docker inspect "$NAME" --format '{{.State.Health.Status}}')"
fi
