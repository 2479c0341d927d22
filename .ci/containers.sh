#!/usr/bin/env bash
# A container engine for tests/test_containers.py (pytest -m container): podman from Debian's
# packages, its settings, a Debian base image and the project's image. For a root shell on a
# Debian machine without a Docker daemon or an image registry (the build machines); run it from
# anywhere, as often as you like: what is there is kept, and the project image is rebuilt only
# when its sources, Dockerfile or base image changed (a label on the image records their hash).
#
#   bash .ci/containers.sh
#   . /tmp/dmpc-containers/env     # the settings, for podman and podman-compose by hand
#
# Quiet: one line per part with its time; on failure the part's log (all logs in $CONF_DIR/logs).
#   engine    apt-get install podman runc podman-compose debootstrap
#   settings  containers.conf: runc and cgroupfs (crun refuses this machine's cgroup setup), no
#             default ulimits (setting RLIMIT_NOFILE/NPROC is not permitted here), events to a
#             file. storage.conf: overlay if this machine mounts an overlay, else vfs (every
#             container and every build step a full copy of the image: several times slower)
#   base      localhost/bookworm-py:local, a debootstrap of Debian with python3 and its venv
#             module from the machine's Debian mirror (no image registry is reachable); made once
#   image     localhost/dmpc:latest from the Dockerfile (BASE=that image), built with the host's
#             network and CA bundle (the package index is reached through them)
# Settings (no secrets) go to $DMPC_CONTAINERS_DIR (default /tmp/dmpc-containers; the test reads
# the same variable), images and containers to /var/lib/dmpc-containers/<driver>;
# DMPC_CONTAINERS_DRIVER=vfs forces the slow storage driver.
set -euo pipefail
cd "$(dirname "$0")/.."

CONF_DIR=${DMPC_CONTAINERS_DIR:-/tmp/dmpc-containers}
STORE=/var/lib/dmpc-containers
BASE_IMAGE=localhost/bookworm-py:local
IMAGE=localhost/dmpc:latest
mkdir -p "$CONF_DIR/logs" "$STORE"
export CONTAINERS_CONF=$CONF_DIR/containers.conf CONTAINERS_STORAGE_CONF=$CONF_DIR/storage.conf

part() {  # part NAME COMMAND...: run quietly, print the time, or the log and fail
    local name=$1 start=$SECONDS log=$CONF_DIR/logs/$1.log
    shift
    if ! "$@" >"$log" 2>&1; then
        echo "containers.sh: $name FAILED after $((SECONDS - start)) s; the end of $log:" >&2
        tail -n 40 "$log" >&2
        exit 1
    fi
    echo "containers.sh: $name: $((SECONDS - start)) s"
}

engine() {
    if command -v podman && command -v podman-compose && command -v runc && command -v debootstrap; then
        return 0
    fi
    apt-get update -q
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q podman runc podman-compose debootstrap
}

overlay_mounts() {  # can this machine mount an overlay where the images go?
    local d ok=1
    d=$(mktemp -d "$STORE/probe.XXXXXX")
    mkdir "$d/lower" "$d/upper" "$d/work" "$d/merged"
    if mount -t overlay overlay -o "lowerdir=$d/lower,upperdir=$d/upper,workdir=$d/work" "$d/merged"; then
        umount "$d/merged"
        ok=0
    fi
    rm -rf "$d"
    return $ok
}

settings() {
    local driver=${DMPC_CONTAINERS_DRIVER:-}  # overlay or vfs, to choose; by default what works
    if [ -z "$driver" ]; then
        driver=vfs
        if overlay_mounts; then driver=overlay; fi
    fi
    cat >"$CONF_DIR/containers.conf" <<'EOF'
[containers]
default_ulimits = []

[engine]
runtime = "runc"
cgroup_manager = "cgroupfs"
events_logger = "file"
EOF
    cat >"$CONF_DIR/storage.conf" <<EOF
[storage]
driver = "$driver"
runroot = "/run/dmpc-containers/$driver"
graphroot = "$STORE/$driver"
EOF
    printf 'export CONTAINERS_CONF=%q CONTAINERS_STORAGE_CONF=%q\n' "$CONTAINERS_CONF" "$CONTAINERS_STORAGE_CONF" >"$CONF_DIR/env"
    podman info --format '{{.Host.OCIRuntime.Name}} {{.Store.GraphDriverName}}'
}

debian_mirror() {  # the first Debian mirror apt uses here (deb822 or one-line sources)
    local uri
    uri=$(grep -hs -E '^URIs:.*/debian/?$' /etc/apt/sources.list.d/*.sources | awk '{print $2}' | head -n1 || true)
    [ -n "$uri" ] || uri=$(grep -hs -E '^deb .*/debian/? ' /etc/apt/sources.list /etc/apt/sources.list.d/*.list \
                           | awk '{print ($2 ~ /^\[/) ? $3 : $2}' | head -n1 || true)
    echo "${uri:-http://deb.debian.org/debian}"
}

base() {
    podman image exists "$BASE_IMAGE" && return 0
    local suite rootfs
    suite=$(. /etc/os-release && echo "${VERSION_CODENAME:-bookworm}")
    rm -rf "$STORE"/rootfs.*  # left by a run that failed half-way
    rootfs=$(mktemp -d "$STORE/rootfs.XXXXXX")
    debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates "$suite" "$rootfs" "$(debian_mirror)"
    rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/*
    tar -C "$rootfs" -c . | podman import --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
        --change 'CMD ["/bin/bash"]' - "$BASE_IMAGE"
    rm -rf "$rootfs"
}

sources_hash() {  # what the image is made of: the build context (what .dockerignore lets in), the base
    { find pyproject.toml README.md dmpc agents coordinator plant messages scenarios deploy Dockerfile .dockerignore \
          -type f ! -name '*.pyc' ! -path '*/__pycache__/*' ! -path '*.egg-info/*' -print0 | sort -z | xargs -0 sha256sum
      podman image inspect --format '{{.Id}}' "$BASE_IMAGE"; } | sha256sum | cut -c1-16
}

image() {
    local hash layers=true
    hash=$(sources_hash)
    if [ "$(podman image inspect --format '{{index .Labels "dmpc.sources"}}' "$IMAGE" 2>/dev/null)" = "$hash" ]; then
        echo "$IMAGE is up to date ($hash)"
        return 0
    fi
    # With vfs every cached step is a full copy of the 1 GB image (three times slower): one commit.
    [ "$(podman info --format '{{.Store.GraphDriverName}}')" = vfs ] && layers=false
    podman build --layers="$layers" --network=host --isolation=chroot -v /etc/ssl/certs:/etc/ssl/certs:ro \
        --build-arg "BASE=$BASE_IMAGE" --label "dmpc.sources=$hash" -t "$IMAGE" .
    podman image prune -f  # the previous build's image, now untagged
}

part engine engine
part settings settings
part base base
part image image
echo "containers.sh: ready ($(tail -n1 "$CONF_DIR/logs/settings.log")): $(podman images --format '{{.Repository}}:{{.Tag}} {{.Size}}' | paste -sd' ')"
