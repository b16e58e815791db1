#!/usr/bin/env bash
# Build the local base image localhost/slamperf-base:bookworm without any registry.
#
# No container registry is reachable here, only Debian's mirror, so the image is a
# debootstrap minbase root file system imported into podman. The tarball is cached
# under $STATE/cache so a wiped podman store is refilled in seconds; the image itself
# is built only when missing. The project's Dockerfiles use
# `ARG BASE=localhost/slamperf-base:bookworm`.
set -euo pipefail
# shellcheck source=tests/services/lib.sh
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"

MIRROR="${SLAMPERF_DEBIAN_MIRROR:-http://deb.debian.org/debian}"
TARBALL="$STATE/cache/slamperf-base-bookworm.tar"

if podman image exists "$BASE_IMAGE" 2>/dev/null; then
    log "base image $BASE_IMAGE present"
    exit 0
fi

mkdir -p "$STATE/cache"
if [[ ! -s "$TARBALL" ]]; then
    rootfs="$STATE/cache/rootfs.tmp"
    rm -rf "$rootfs"
    log "debootstrap --variant=minbase bookworm from $MIRROR (about 30 s)"
    if ! debootstrap --variant=minbase bookworm "$rootfs" "$MIRROR" \
        >"$STATE/cache/debootstrap.log" 2>&1; then
        rm -rf "$rootfs"
        die_log "debootstrap of bookworm failed" "$STATE/cache/debootstrap.log"
    fi
    # Keep the image small and free of this machine's apt lists.
    rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/*
    tar -C "$rootfs" -c . >"$TARBALL.tmp"
    mv "$TARBALL.tmp" "$TARBALL"
    rm -rf "$rootfs"
fi

log "importing $TARBALL as $BASE_IMAGE"
podman import \
    --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'CMD ["/bin/bash"]' \
    --quiet "$TARBALL" "$BASE_IMAGE" >/dev/null ||
    die "podman import of $TARBALL failed"
podman image exists "$BASE_IMAGE" || die "image $BASE_IMAGE missing after import"
log "base image $BASE_IMAGE built"
