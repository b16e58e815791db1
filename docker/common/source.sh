#!/bin/bash
# Fetch one pinned upstream source tree inside an image build and apply the project's patches.
#
#   source.sh NAME COMMIT SHA256 URL DEST [PATCH_DIR]
#
# SOURCE=vendor (the default): /vendor/NAME-<12-hex commit>.tar.gz, a snapshot as in
# ../shared/vendor (mounted by docker/build.sh), checked against SHA256 and the full commit in
# its MISSING.txt. SOURCE=git: clone URL and check out COMMIT (needs network). Then every
# PATCH_DIR/*.patch is applied in name order; a patch that does not apply fails the build with
# a line naming it. Each error line starts with "slamperf:" so docker/build.sh can show it.
set -euo pipefail
name=$1 commit=$2 sha=$3 url=$4 dest=$5 patches=${6:-}
fail() { echo "slamperf: $*" >&2; exit 1; }

case ${SOURCE:-vendor} in
    vendor)
        archive=/vendor/$name-${commit:0:12}.tar.gz
        [[ -f $archive ]] || fail "$name: source archive $(basename "$archive") not found in the" \
            "vendor folder (docker/build.sh mounts SLAMPERF_VENDOR, default ../shared/vendor;" \
            "or build with SOURCE=git where the network reaches upstream)"
        got=$(sha256sum "$archive" | cut -d' ' -f1)
        [[ $got == "$sha" ]] || fail "$name: $(basename "$archive") has sha256 $got; expected" \
            "$sha (the snapshot of commit $commit)"
        tmp=$(mktemp -d)
        tar -C "$tmp" -xzf "$archive"
        top=$tmp/$name-${commit:0:12}
        [[ -d $top ]] || fail "$name: $(basename "$archive") does not unpack to $name-${commit:0:12}/"
        recorded=$(sed -n 's/^source commit: *//p' "$top/MISSING.txt" 2>/dev/null || true)
        [[ $recorded == "$commit" ]] || fail "$name: $(basename "$archive") is a snapshot of" \
            "commit '${recorded:-?}'; expected $commit"
        mkdir -p "$(dirname "$dest")"
        mv "$top" "$dest"
        rm -rf "$tmp"
        echo "slamperf: $name $commit from $(basename "$archive") (sha256 verified)"
        ;;
    git)
        git clone --quiet "$url" "$dest" || fail "$name: git clone $url failed"
        git -C "$dest" checkout --quiet "$commit" || fail "$name: commit $commit not in $url"
        [[ $(git -C "$dest" rev-parse HEAD) == "$commit" ]] || fail "$name: HEAD is not $commit"
        rm -rf "$dest/.git"
        echo "slamperf: $name $commit cloned from $url"
        ;;
    *) fail "SOURCE=${SOURCE}: expected vendor or git" ;;
esac

if [[ -n $patches && -d $patches ]]; then
    for p in "$patches"/*.patch; do
        [[ -e $p ]] || continue
        # The first line of each patch says why it is needed.
        echo "slamperf: applying $(basename "$p"): $(head -n 1 "$p")"
        patch -d "$dest" -p1 --forward --batch --quiet <"$p" ||
            fail "$name: patch $(basename "$p") does not apply to commit $commit"
    done
fi
