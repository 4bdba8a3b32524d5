#!/usr/bin/env bash
# Make the local base images with debootstrap, for a Docker engine that cannot pull
# python:3.11-slim-bookworm / python:3.11-bookworm from a registry:
#
#   trepang-base:bookworm    Debian bookworm (minbase) + python3.11, python3-venv, tini, CA
#                            certificates: the runtime stages (BASE_IMAGE)
#   trepang-build:bookworm   the same + binutils (strip): the stages that install the wheels
#                            (BUILD_IMAGE); the same Python, so the venv they make runs on the base
#
# A build from them needs no package index.
#
#   deploy/make-base.sh [MIRROR]     (root; debootstrap and a Docker engine installed)
#
# `make images` runs it when the images are missing and no registry answers.
set -euo pipefail

MIRROR="${1:-http://deb.debian.org/debian}"
BASE_TAG="${TREPANG_BASE_TAG:-trepang-base:bookworm}"
BUILD_TAG="${TREPANG_BUILD_TAG:-trepang-build:bookworm}"
PACKAGES="python3,python3-venv,tini,ca-certificates"
BUILD_PACKAGES="binutils"   # apt-get install list

if ! command -v debootstrap >/dev/null; then
    echo "make-base: debootstrap is not installed (apt-get install -y debootstrap)" >&2
    exit 1
fi
if [ "$(id -u)" -ne 0 ]; then
    echo "make-base: debootstrap needs root (run it with sudo)" >&2
    exit 1
fi

ROOT="$(mktemp -d /tmp/trepang-base.XXXXXX)"
trap 'rm -rf "$ROOT"' EXIT

import_root() {  # TAG: the root folder as an image, without package lists, caches and docs
    chroot "$ROOT" apt-get clean
    rm -rf "$ROOT"/var/lib/apt/lists/* "$ROOT"/usr/share/doc/* "$ROOT"/usr/share/man/* \
        "$ROOT"/usr/share/locale/* "$ROOT"/var/log/*.log "$ROOT"/var/cache/debconf/*-old
    echo "make-base: importing $1"
    tar -C "$ROOT" -c . | docker import --change 'CMD ["/bin/bash"]' --change 'ENV LANG=C.UTF-8' - "$1" >/dev/null
}

echo "make-base: debootstrap bookworm ($PACKAGES) from $MIRROR into $ROOT"
debootstrap --variant=minbase --include="$PACKAGES" bookworm "$ROOT" "$MIRROR"
import_root "$BASE_TAG"
echo "make-base: + $BUILD_PACKAGES"
cp /etc/resolv.conf "$ROOT/etc/resolv.conf"
chroot "$ROOT" apt-get update -q >/dev/null
chroot "$ROOT" env DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends $BUILD_PACKAGES >/dev/null
rm -f "$ROOT/etc/resolv.conf"
import_root "$BUILD_TAG"
docker image ls --filter=reference="$BASE_TAG" --filter=reference="$BUILD_TAG"
