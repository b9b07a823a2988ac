#!/usr/bin/env bash
# Build the demo image for real and check that it works; .ci/run runs this after the tests.
#
#   bash scripts/docker-smoke.sh    # as root on Debian (apt-get); 5-16 min cold, 2.5-6.5 warm (docs/docker.md)
#
#  1. Engine: Debian's docker.io (its client, which builds with BuildKit); if no engine answers,
#     dockerd is started here (host networking only; niced for the build, then restarted at
#     normal priority for the container) and stopped at the end. An engine that was already
#     running is used and left running.
#  2. Base image debian:bookworm-slim: pulled if possible, otherwise made from Debian's archive
#     with debootstrap through apt's own mirror and slimmed like the official image; the rootfs
#     tarball is cached in $SACCLF_SMOKE_CACHE, the image stays in the engine.
#  3. Image sacclf and sacclf:<version>, built with --network host (no bridge here). torch comes
#     from this machine's pip wheel directory when it holds the locked build (served to the build
#     over loopback HTTP), else from the pytorch CPU index (the Dockerfile's default). The build
#     context is checked first: only what the Dockerfile copies.
#  4. A container on a free port that is not 8080, with a runs directory mounted: the page
#     answers, training steps rise in the run record on the volume, the numba kernels were loaded
#     and not compiled (`docker diff`: the container's numba cache is unchanged), and the
#     HEALTHCHECK reports healthy, probing that port.
#  5. chromium (Playwright, scripts/docker_smoke_browser.py): a tab without the passcode the
#     container printed is read-only, a tab with it operates the run; a screenshot.
#  6. docker stop (SIGTERM): exit status 0 and a checkpoint on the mounted volume.
#  7. Clean-up: the container, helpers, temporary files, the engine if started here, the image
#     that a new build replaced. The images and the build cache stay for the next run (an engine
#     started here keeps at most 8 GB of build cache).
# It prints the image size and its largest parts, the build time and the time from `docker run`
# to the first training step, and fails when that is over 30 s (target: 15 s).
#
# Environment: SACCLF_SMOKE_CACHE (default /var/cache/sacclf-docker-smoke: the base rootfs
# tarball, dockerd's log), SACCLF_SMOKE_OUT (default out/docker-smoke: build and container logs,
# screenshot, report), DOCKER (default /usr/bin/docker, Debian's client), SACCLF_SMOKE_WHEEL_PORT
# (default 47613: the loopback port that serves torch's wheel to the build).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD

CACHE=${SACCLF_SMOKE_CACHE:-/var/cache/sacclf-docker-smoke}
OUT=${SACCLF_SMOKE_OUT:-$ROOT/out/docker-smoke}
DOCKER=${DOCKER:-/usr/bin/docker}
export DOCKER_BUILDKIT=1
FIRST_STEP_LIMIT=30
FIRST_STEP_TARGET=15
IMAGE=sacclf
BASE=debian:bookworm-slim
WHEEL_PORT=${SACCLF_SMOKE_WHEEL_PORT:-47613}  # fixed: the URL is a build argument, so part of the cache key

now() { date +%s.%N; }
since() { python3 -c "import sys; print(f'{float(sys.argv[2]) - float(sys.argv[1]):.1f}')" "$1" "$(now)"; }
log() { printf '[docker-smoke %s] %s\n' "$(date +%T)" "$*"; }
fail() { log "FAILED: $*" >&2; exit 1; }
T_START=$(now)
mkdir -p "$CACHE" "$OUT"
TMP=$(mktemp -d /tmp/sacclf-docker-smoke.XXXXXX)
REPORT=$OUT/report.txt
: >"$REPORT"
report() { log "$*"; printf '%s\n' "$*" >>"$REPORT"; }

DOCKERD_PID=
WHEEL_SERVER_PID=
CONTAINER=
start_dockerd() {  # at niceness $1
    local t
    t=$(now)
    nice -n "$1" /usr/sbin/dockerd --iptables=false --ip6tables=false --bridge=none --ip-forward=false \
        --ip-masq=false --storage-driver=overlay2 >>"$CACHE/dockerd.log" 2>&1 &
    DOCKERD_PID=$!
    for _ in $(seq 1 120); do
        "$DOCKER" info >/dev/null 2>&1 && break
        kill -0 "$DOCKERD_PID" 2>/dev/null || { tail -20 "$CACHE/dockerd.log" >&2; fail "dockerd exited"; }
        sleep 0.5
    done
    "$DOCKER" info >/dev/null 2>&1 || fail "dockerd did not answer within 60 s (see $CACHE/dockerd.log)"
    report "dockerd started in $(since "$t") s (pid $DOCKERD_PID, niceness $1)"
}
stop_dockerd() {
    log "stopping the dockerd started here (pid $DOCKERD_PID)"
    kill -TERM "$DOCKERD_PID" 2>/dev/null
    for _ in $(seq 1 60); do kill -0 "$DOCKERD_PID" 2>/dev/null || break; sleep 0.5; done
    if kill -0 "$DOCKERD_PID" 2>/dev/null; then log "dockerd $DOCKERD_PID still running after 30 s"; return 1; fi
    DOCKERD_PID=
}
cleanup() {
    local status=$?
    set +e
    if [ -n "$CONTAINER" ] && "$DOCKER" container inspect "$CONTAINER" >/dev/null 2>&1; then
        "$DOCKER" logs "$CONTAINER" >"$OUT/container.log" 2>&1
        "$DOCKER" rm -f "$CONTAINER" >/dev/null 2>&1
    fi
    [ -n "$WHEEL_SERVER_PID" ] && kill "$WHEEL_SERVER_PID" 2>/dev/null && wait "$WHEEL_SERVER_PID" 2>/dev/null
    rm -rf "$TMP"
    [ -n "$DOCKERD_PID" ] && stop_dockerd
    [ "$status" = 0 ] || log "FAILED (exit $status); logs in $OUT" >&2
    exit "$status"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

# --- what the smoke needs, from nothing ------------------------------------------------------------
need=()
[ -x /usr/sbin/dockerd ] && [ -x /usr/bin/docker ] || need+=(docker.io)
command -v debootstrap >/dev/null || need+=(debootstrap)
command -v curl >/dev/null || need+=(curl)
if [ "${#need[@]}" -gt 0 ]; then
    [ "$(id -u)" = 0 ] || fail "needs root to install ${need[*]} (apt-get) and to run dockerd"
    log "installing ${need[*]} from Debian's archive"
    t=$(now)
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
    report "apt-get install ${need[*]}: $(since "$t") s"
fi
if [ ! -x /usr/bin/chromium ] || ! .venv/bin/python -c "import playwright" 2>/dev/null; then
    log "the browser check needs chromium and the venv's Playwright: bash scripts/setup.sh"
    bash scripts/setup.sh
fi

# --- 1. a container engine -------------------------------------------------------------------------
if "$DOCKER" info >/dev/null 2>&1; then
    log "using the container engine that runs already ($("$DOCKER" version -f '{{.Server.Version}}'))"
else
    log "starting dockerd for the build, niced (host networking only; log $CACHE/dockerd.log)"
    : >"$CACHE/dockerd.log"
    start_dockerd 10
fi

# --- 2. the base image -----------------------------------------------------------------------------
# apt's mirror for a suite: apt-get indextargets knows it once apt-get update has run; else the
# sources files; else Debian's own redirector.
mirror_of() {
    local suite=$1 site
    # shellcheck disable=SC2016  # $(SITE) is apt's field, not the shell's
    site=$(apt-get indextargets --format '$(SITE)' "Codename: $suite" 'Identifier: Packages' 2>/dev/null | head -1)
    if [ -z "$site" ]; then
        site=$(grep -hsE "^(URIs:|deb )" /etc/apt/sources.list /etc/apt/sources.list.d/*.list \
                   /etc/apt/sources.list.d/*.sources | grep -o 'https\?://[^ ]*' | grep -v -- '-security' | head -1)
    fi
    echo "${site:-http://deb.debian.org/debian}"
}

# What the official slim image does to a debootstrap rootfs: no documentation, manual pages or
# translations, now or from later apt-get installs; no apt caches or package lists.
slim_rootfs() {
    local r=$1 mirror=$2 security=$3
    cat >"$r/etc/dpkg/dpkg.cfg.d/docker-slim" <<'EOF'
path-exclude /usr/share/doc/*
path-include /usr/share/doc/*/copyright
path-exclude /usr/share/groff/*
path-exclude /usr/share/info/*
path-exclude /usr/share/linda/*
path-exclude /usr/share/lintian/*
path-exclude /usr/share/locale/*
path-exclude /usr/share/man/*
EOF
    cat >"$r/etc/apt/apt.conf.d/docker-clean" <<'EOF'
DPkg::Post-Invoke { "rm -f /var/cache/apt/archives/*.deb /var/cache/apt/archives/partial/*.deb /var/cache/apt/*.bin || true"; };
APT::Update::Post-Invoke { "rm -f /var/cache/apt/archives/*.deb /var/cache/apt/archives/partial/*.deb /var/cache/apt/*.bin || true"; };
Dir::Cache::pkgcache "";
Dir::Cache::srcpkgcache "";
EOF
    echo 'Acquire::Languages "none";' >"$r/etc/apt/apt.conf.d/docker-no-languages"
    echo 'Acquire::GzipIndexes "true";' >"$r/etc/apt/apt.conf.d/docker-gzip-indexes"
    echo 'Apt::AutoRemove::SuggestsImportant "false";' >"$r/etc/apt/apt.conf.d/docker-autoremove-suggests"
    printf '#!/bin/sh\nexit 101\n' >"$r/usr/sbin/policy-rc.d" && chmod 755 "$r/usr/sbin/policy-rc.d"
    rm -f "$r/etc/apt/sources.list"
    cat >"$r/etc/apt/sources.list.d/debian.sources" <<EOF
Types: deb
URIs: $mirror
Suites: bookworm bookworm-updates
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg

Types: deb
URIs: $security
Suites: bookworm-security
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
EOF
    find "$r/usr/share/doc" -mindepth 1 ! -type d ! -name copyright -delete
    find "$r/usr/share/doc" -mindepth 1 -type d -empty -delete
    rm -rf "$r"/usr/share/{groff,info,linda,lintian,locale,man}/* "$r"/var/lib/apt/lists/* "$r"/var/cache/apt/*.bin \
        "$r"/var/cache/apt/archives/*.deb "$r"/var/cache/debconf/*-old "$r"/var/lib/dpkg/*-old \
        "$r/etc/hostname" "$r/etc/resolv.conf"
    find "$r/var/log" -type f -delete
}

if "$DOCKER" image inspect "$BASE" >/dev/null 2>&1; then
    log "base image $BASE: in the engine"
elif timeout 60 "$DOCKER" pull -q "$BASE" >/dev/null 2>&1; then
    log "base image $BASE: pulled"
else
    tarball=$CACHE/debian-bookworm-slim.tar
    t=$(now)
    if [ ! -s "$tarball" ]; then
        mirror=$(mirror_of bookworm)
        security=$(mirror_of bookworm-security)
        [ "$security" = "$mirror" ] && security=${mirror%/debian}/debian-security
        log "base image $BASE cannot be pulled: debootstrap --variant=minbase bookworm from $mirror"
        rootfs=$TMP/rootfs
        nice -n 10 debootstrap --variant=minbase bookworm "$rootfs" "$mirror" >"$OUT/debootstrap.log" 2>&1 \
            || { tail -20 "$OUT/debootstrap.log" >&2; fail "debootstrap"; }
        slim_rootfs "$rootfs" "$mirror" "$security"
        tar --numeric-owner -C "$rootfs" -cf "$tarball.part" . && mv "$tarball.part" "$tarball"
        rm -rf "$rootfs"
    fi
    "$DOCKER" import --change 'CMD ["bash"]' --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
        "$tarball" "$BASE" >/dev/null
    report "base image $BASE made from Debian's archive in $(since "$t") s ($(du -m "$tarball" | cut -f1) MB rootfs, cached in $tarball)"
fi

# --- 3. the image ----------------------------------------------------------------------------------
VERSION=$(sed -n 's/^version = "\(.*\)"$/\1/p' pyproject.toml)
TORCH=$(sed -n 's/^torch==//p' docker/requirements.lock)
{ [ -n "$VERSION" ] && [ -n "$TORCH" ]; } || fail "no version in pyproject.toml or no torch pin in docker/requirements.lock"

# the build context: only what the Dockerfile copies (.dockerignore), nothing of runs, caches, venv
printf 'FROM scratch\nCOPY . /\n' >"$TMP/Dockerfile.context"
"$DOCKER" build -q --network host -f "$TMP/Dockerfile.context" --output "type=local,dest=$TMP/context" . >/dev/null
for path in pyproject.toml README.md docker/requirements.lock sacclf_core/__init__.py app/__main__.py static; do
    [ -e "$TMP/context/$path" ] || fail "the build context lacks $path (.dockerignore)"
done
stray=$(cd "$TMP/context" && find . \( -name .git -o -name .venv -o -name runs -o -name __pycache__ -o -name '*.pyc' \
    -o -name '.*_cache' -o -name tests -o -name docs -o -name out \) -print | head -5)
[ -z "$stray" ] || fail "the build context holds $stray (.dockerignore)"
report "build context: $(du -sh "$TMP/context" | cut -f1), $(find "$TMP/context" -type f | wc -l) files"
rm -rf "$TMP/context"

# torch: the locked build from pip's wheel directory (pip config list, PIP_FIND_LINKS) when it is there
build_args=()
wheel=
for dir in $( (python3 -m pip config list 2>/dev/null || true) | sed -n "s/^[^=]*find-links='\(.*\)'$/\1/p") \
           ${PIP_FIND_LINKS:-}; do
    dir=${dir#file://}
    for f in "$dir"/torch-"$TORCH"-cp311-cp311-*_"$(uname -m)".whl; do
        [ -f "$f" ] && wheel=$f && break 2
    done
done
if [ -n "$wheel" ]; then
    if python3 -c "import socket, sys; socket.create_connection(('127.0.0.1', int(sys.argv[1])), 1)" "$WHEEL_PORT" 2>/dev/null; then
        busy=$WHEEL_PORT
        WHEEL_PORT=$(python3 -c "import socket; s = socket.socket(); s.bind(('127.0.0.1', 0)); print(s.getsockname()[1])")
        log "port $busy busy: wheels on $WHEEL_PORT (so the build cache misses from the torch layer on)"
    fi
    mkdir "$TMP/wheels" && ln -s "$wheel" "$TMP/wheels/"
    python3 -m http.server --bind 127.0.0.1 --directory "$TMP/wheels" "$WHEEL_PORT" >"$OUT/wheel-server.log" 2>&1 &
    WHEEL_SERVER_PID=$!
    for _ in $(seq 1 50); do curl -fs "http://127.0.0.1:$WHEEL_PORT/" >/dev/null && break; sleep 0.1; done
    build_args+=(--build-arg "TORCH_FIND_LINKS=http://127.0.0.1:$WHEEL_PORT/")
    log "torch $TORCH from $wheel (served on 127.0.0.1:$WHEEL_PORT)"
else
    log "torch $TORCH from the Dockerfile's default, the pytorch CPU index"
fi

# pip's CA bundle (pip config list, PIP_CERT): where HTTPS goes through an inspecting proxy, the
# build's pip needs it too; a build secret, so it stays out of the image
cert=$( (python3 -m pip config list 2>/dev/null || true) | sed -n "s/^[^=]*\.cert='\(.*\)'$/\1/p" | tail -1)
cert=${PIP_CERT:-$cert}
if [ -n "$cert" ] && [ -s "$cert" ]; then
    build_args+=(--secret "id=pip-cert,src=$cert")
    log "pip's CA bundle for the build: $cert"
fi

old_id=$("$DOCKER" image inspect -f '{{.Id}}' "$IMAGE:$VERSION" 2>/dev/null || true)
log "building $IMAGE:$VERSION (log $OUT/build.log)"
t=$(now)
nice -n 10 "$DOCKER" build --network host --progress=plain "${build_args[@]}" -t "$IMAGE:$VERSION" -t "$IMAGE" . \
    >"$OUT/build.log" 2>&1 || { tail -40 "$OUT/build.log" >&2; fail "docker build"; }
BUILD_S=$(since "$t")
if [ -n "$WHEEL_SERVER_PID" ]; then kill "$WHEEL_SERVER_PID"; wait "$WHEEL_SERVER_PID" 2>/dev/null || true; fi
WHEEL_SERVER_PID=
new_id=$("$DOCKER" image inspect -f '{{.Id}}' "$IMAGE:$VERSION")
steps=$(grep -cE '^#[0-9]+ \[' "$OUT/build.log" || true)
cached=$(grep -cE '^#[0-9]+ CACHED' "$OUT/build.log" || true)
if [ -n "$old_id" ] && [ "$old_id" != "$new_id" ] && [ -z "$("$DOCKER" image inspect -f '{{.RepoTags}}' "$old_id" 2>/dev/null | tr -d '[]')" ]; then
    "$DOCKER" rmi "$old_id" >/dev/null 2>&1 || true
fi
if [ -n "$DOCKERD_PID" ]; then  # our own engine: its build cache keeps the last builds, not every one
    "$DOCKER" builder prune -f --keep-storage 8GB >/dev/null 2>&1 || true
fi
SIZE=$("$DOCKER" image inspect -f '{{.Size}}' "$IMAGE:$VERSION")
report "build: $BUILD_S s ($cached of $steps steps cached)"
report "image $IMAGE:$VERSION: $((SIZE / 1000000)) MB"
report "  its layers (MB, largest first):"
"$DOCKER" history --no-trunc --format '{{.Size}}|{{.CreatedBy}}' "$IMAGE:$VERSION" \
    | python3 -c "
import re, sys
units = {'B': 1e-6, 'kB': 1e-3, 'KB': 1e-3, 'MB': 1, 'GB': 1e3}
rows = []
for line in sys.stdin:
    size, _, cmd = line.rstrip('\n').partition('|')
    m = re.fullmatch(r'([0-9.]+)\s*([kKMG]?B)', size.strip())
    mb = float(m.group(1)) * units[m.group(2)] if m else 0.0
    cmd = re.sub(r'\s+', ' ', re.sub(r'^/bin/sh -c (#\(nop\) )?', '', cmd)).strip()
    rows.append((mb, cmd))
for mb, cmd in sorted(rows, reverse=True)[:6]:
    print(f'  {mb:8.1f}  {cmd[:110]}')
" | tee -a "$REPORT"
report "  the venv's largest packages (MB):"
"$DOCKER" run --rm --network host --entrypoint sh "$IMAGE:$VERSION" -c \
    'cd /opt/venv/lib/python3.11/site-packages && du -sm -- * | sort -rn | head -6 | tr "\n" " "; echo; du -sm /opt/sacclf/numba-cache' \
    | sed 's/^/    /' | tee -a "$REPORT"

# --- 4. a container ------------------------------------------------------------------------------
if [ -n "$DOCKERD_PID" ]; then
    # the engine started here ran the build niced; its containers would be too (a starved
    # dashboard is no measure of the demo's start-up), so it runs them at normal priority
    log "restarting the dockerd started here at normal priority for the container"
    stop_dockerd || fail "dockerd did not stop"
    start_dockerd 0
fi
PORT=$(python3 -c "
import socket
while True:
    s = socket.socket(); s.bind(('0.0.0.0', 0)); p = s.getsockname()[1]; s.close()
    if p != 8080: print(p); break")
RUNS=$TMP/runs
mkdir -p "$RUNS" && chown 10001:10001 "$RUNS"   # the image's user
CONTAINER=sacclf-smoke-$$
log "docker run $IMAGE:$VERSION --port $PORT (runs volume $RUNS)"
T_RUN=$(now)
"$DOCKER" run -d --name "$CONTAINER" --network host -v "$RUNS:/home/sacclf/runs" "$IMAGE:$VERSION" --port "$PORT" >/dev/null

running() { [ "$("$DOCKER" inspect -f '{{.State.Running}}' "$CONTAINER")" = true ]; }
died() { "$DOCKER" logs "$CONTAINER" 2>&1 | tail -30 >&2; fail "$1"; }
last_step() {  # the last complete record's step in the run's steps.jsonl, 0 if none yet
    python3 - "$RUNS" <<'EOF'
import glob, json, sys
files = sorted(glob.glob(sys.argv[1] + "/dashboard-*/steps.jsonl"))
lines = open(files[-1]).read().split("\n")[:-1] if files else []
print(json.loads(lines[-1])["step"] if lines else 0)
EOF
}

URL=
for _ in $(seq 1 600); do
    URL=$("$DOCKER" logs "$CONTAINER" 2>&1 | sed -n 's/^SAC-CLF dashboard: \(http:[^ ]*\).*/\1/p' | head -1)
    [ -n "$URL" ] && break
    running || died "the container exited before serving"
    sleep 0.1
done
[ -n "$URL" ] || died "no dashboard URL in the container's log within 60 s"
[ "$URL" = "http://127.0.0.1:$PORT" ] || died "the dashboard serves $URL, not port $PORT"
for _ in $(seq 1 300); do curl -fs -o "$TMP/page.html" "$URL/" && break; sleep 0.1; done
grep -qi '<html' "$TMP/page.html" || died "$URL/ does not answer with the page"
PAGE_S=$(since "$T_RUN")
PASSCODE=$("$DOCKER" logs "$CONTAINER" 2>&1 | sed -n 's/.*operator passcode (generated for this start only): \([^ ]*\)$/\1/p')
[ -n "$PASSCODE" ] || died "the container printed no operator passcode"

for _ in $(seq 1 1200); do
    [ "$(last_step)" -gt 0 ] && break
    running || died "the container exited before training"
    sleep 0.1
done
FIRST_STEP_S=$(since "$T_RUN")
step1=$(last_step)
[ "$step1" -gt 0 ] || died "no training step in the run record within 120 s"
START_S=$(python3 - "$RUNS" "$T_RUN" <<'EOF'
import glob, json, sys
path = sorted(glob.glob(sys.argv[1] + "/dashboard-*/events.jsonl"))[-1]
start = next(e for e in map(json.loads, open(path)) if e["event"] == "start")
print(f"{start['time'] - float(sys.argv[2]):.1f}")
EOF
)
sleep 5
step2=$(last_step)
[ "$step2" -gt "$step1" ] || died "training does not advance: step $step1, 5 s later $step2"
report "docker run -> page served: $PAGE_S s; -> training loop started: $START_S s (events.jsonl);" \
    "-> first training step in steps.jsonl: $FIRST_STEP_S s (written every 2 s; limit $FIRST_STEP_LIMIT s, target $FIRST_STEP_TARGET s)"
report "training advances: step $step1, 5 s later step $step2"
compiled=$("$DOCKER" diff "$CONTAINER" | grep -c '/opt/sacclf/numba-cache/' || true)
[ "$compiled" = 0 ] || { "$DOCKER" diff "$CONTAINER" | grep numba-cache >&2; died "numba compiled in the container"; }
report "numba kernels loaded from the image's cache (docker diff: nothing new in /opt/sacclf/numba-cache)"

for _ in $(seq 1 180); do
    health=$("$DOCKER" inspect -f '{{.State.Health.Status}}' "$CONTAINER")
    [ "$health" = healthy ] || [ "$health" = unhealthy ] && break
    running || died "the container exited before its healthcheck passed"
    sleep 0.5
done
probe=$("$DOCKER" inspect -f '{{range .State.Health.Log}}{{if eq .ExitCode 0}}{{.Output}}{{end}}{{end}}' "$CONTAINER" \
    | sed '/^$/d' | tail -1)
[ "$health" = healthy ] || died "HEALTHCHECK: $health ($("$DOCKER" inspect -f \
    '{{range .State.Health.Log}}{{.Output}}{{end}}' "$CONTAINER" | sed '/^$/d' | tail -1))"
case $probe in *"127.0.0.1:$PORT/"*) ;; *) died "the HEALTHCHECK probed something else: $probe" ;; esac
report "HEALTHCHECK healthy $(since "$T_RUN") s after docker run, on port $PORT: $probe"

# --- 5. chromium ----------------------------------------------------------------------------------
log "chromium: read-only without the passcode, operable with it"
.venv/bin/python scripts/docker_smoke_browser.py --url "$URL" --passcode "$PASSCODE" --runs "$RUNS" \
    --screenshot "$OUT/dashboard.png" || died "the browser check"
report "browser: read-only without the printed passcode, operable with it; screenshot $OUT/dashboard.png"

# --- 6. SIGTERM ------------------------------------------------------------------------------------
t=$(now)
"$DOCKER" stop -t 120 "$CONTAINER" >/dev/null
STOP_S=$(since "$t")
code=$("$DOCKER" inspect -f '{{.State.ExitCode}}' "$CONTAINER")
"$DOCKER" logs "$CONTAINER" >"$OUT/container.log" 2>&1
[ "$code" = 0 ] || { tail -30 "$OUT/container.log" >&2; fail "exit status $code after SIGTERM"; }
grep -q 'SIGTERM: stopping the run' "$OUT/container.log" || fail "the dashboard did not report SIGTERM"
checkpoint=$(python3 - "$RUNS" <<'EOF'
import glob, json, os, sys
for latest in sorted(glob.glob(sys.argv[1] + "/dashboard-*/checkpoints/latest.json")):
    run = os.path.dirname(latest)
    model = os.path.join(run, json.load(open(latest))["dir"], "model.zip")
    if os.path.isfile(model):
        print(os.path.relpath(model, sys.argv[1]))
EOF
)
[ -n "$checkpoint" ] || fail "no checkpoint on the mounted volume"
report "docker stop (SIGTERM): exit 0 after $STOP_S s; checkpoint on the volume: runs/$checkpoint"

# --- 7. done (the EXIT trap cleans up) -------------------------------------------------------------
python3 -c "import sys; sys.exit(float(sys.argv[1]) > float(sys.argv[2]))" "$FIRST_STEP_S" "$FIRST_STEP_LIMIT" \
    || fail "first training step after $FIRST_STEP_S s > $FIRST_STEP_LIMIT s"
python3 -c "import sys; sys.exit(float(sys.argv[1]) > float(sys.argv[2]))" "$FIRST_STEP_S" "$FIRST_STEP_TARGET" \
    || log "note: first training step after $FIRST_STEP_S s, over the $FIRST_STEP_TARGET s target"
report "docker smoke passed in $(since "$T_START") s"
