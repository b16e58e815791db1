#!/usr/bin/env bash
# Build the SLAM images with podman from the local Debian base, skipping what is up to date.
#
#   docker/build.sh [orbslam2] [loam] [project]      (no name: all three; `make images`)
#
# orbslam2 -> localhost/slamperf-orbslam2:latest   docker/orbslam2/Dockerfile, context docker/
# loam     -> localhost/slamperf-loam:latest       docker/loam/Dockerfile, context docker/
# project  -> localhost/slamperf:latest            ./Dockerfile (ORB-SLAM3, KISS-ICP), context .
#
# Sources: SLAMPERF_VENDOR (default ../shared/vendor next to the checkout) holds the pinned
# upstream snapshots; it is mounted read-only at /vendor during the build and each Dockerfile
# checks the archive's sha256 and commit (docker/common/source.sh). Without it, set
# SLAMPERF_SOURCE=git to clone the same commits upstream (needs network).
# An image is rebuilt only when its inputs changed: the hash of its build files, the base
# image id and the source mode is stored in the image label org.slamperf.inputs.
# Build logs: results/images/NAME.log.
set -euo pipefail
REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$REPO"
STATE="${SLAMPERF_SERVICES_DIR:-$REPO/.services}"
[[ -z ${CONTAINERS_CONF:-} && -f $STATE/podman/containers.conf ]] &&
    export CONTAINERS_CONF="$STATE/podman/containers.conf"
BASE="${SLAMPERF_BASE_IMAGE:-localhost/slamperf-base:bookworm}"
VENDOR="${SLAMPERF_VENDOR:-$REPO/../shared/vendor}"
SOURCE="${SLAMPERF_SOURCE:-vendor}"
CA=/etc/ssl/certs/ca-certificates.crt
LOGS="$REPO/results/images"

say() { printf 'images: %s\n' "$*" >&2; }
die() { printf 'images: ERROR: %s\n' "$*" >&2; exit 2; }

command -v podman >/dev/null || die "podman not found (Debian: apt-get install podman runc; make services-up sets it up)"
if ! podman image exists "$BASE"; then
    say "base image $BASE missing; building it (debootstrap, about 30 s)"
    bash "$REPO/tests/services/base_image.sh"
fi
if [[ $SOURCE == vendor ]]; then
    [[ -d $VENDOR ]] || die "source folder $VENDOR not found: set SLAMPERF_VENDOR to the folder" \
        "of the upstream snapshots, or SLAMPERF_SOURCE=git to clone them (needs network)"
    VENDOR="$(cd "$VENDOR" && pwd)"
fi

names=("$@")
((${#names[@]})) || names=(orbslam2 loam project)
mkdir -p "$LOGS"
for name in "${names[@]}"; do
    case $name in
        orbslam2 | loam)
            tag="localhost/slamperf-$name:latest" context=docker file="docker/$name/Dockerfile"
            inputs=(docker/common docker/"$name")
            ;;
        project)
            tag="localhost/slamperf:latest" context=. file=Dockerfile
            inputs=(Dockerfile pyproject.toml README.md slamperf)
            ;;
        *) die "unknown image '$name'; expected orbslam2, loam or project" ;;
    esac
    [[ -f $file ]] || die "$file not found"
    base_id=$(podman image inspect --format '{{.Id}}' "$BASE")
    want=$( {
        echo "$base_id $SOURCE"
        git ls-files -z --cached --others --exclude-standard -- "${inputs[@]}" |
            sort -z | xargs -0 sha256sum
    } | sha256sum | cut -c1-16)
    have=$(podman image inspect --format '{{index .Labels "org.slamperf.inputs"}}' "$tag" 2>/dev/null || true)
    if [[ $have == "$want" ]]; then
        say "$tag is up to date (inputs $want)"
        continue
    fi
    say "building $tag from $file (inputs $want; log $LOGS/$name.log)"
    start=$SECONDS
    args=(build --network host --layers -f "$file" -t "$tag" --label "org.slamperf.inputs=$want"
        --build-arg "BASE=$BASE" --build-arg "SOURCE=$SOURCE")
    [[ -r $CA ]] && args+=(-v "$CA:/run/host-ca.crt:ro")
    [[ $SOURCE == vendor ]] && args+=(-v "$VENDOR:/vendor:ro")
    if ! nice -n 5 podman "${args[@]}" "$context" >"$LOGS/$name.log" 2>&1; then
        reason=$(grep -o 'slamperf: .*' "$LOGS/$name.log" | grep -v 'slamperf: applying' | tail -n 1 || true)
        tail -n 25 "$LOGS/$name.log" | sed 's/^/  | /' >&2
        die "building $tag failed${reason:+: ${reason#slamperf: }} (log: $LOGS/$name.log)"
    fi
    size=$(podman image inspect --format '{{.Size}}' "$tag")
    say "$tag built in $((SECONDS - start)) s, $((size / 1048576)) MiB"
done
