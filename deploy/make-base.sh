#!/usr/bin/env bash
# Make the local base image with debootstrap, for a Docker engine that cannot pull
# python:3.11-slim-bookworm from a registry: trepang-base:bookworm, Debian bookworm (minbase)
# with python3.11, python3-venv, tini and CA certificates, what deploy/Dockerfile's stages
# need, so that a build from it needs no package index.
#
#   deploy/make-base.sh [TAG] [MIRROR]      (root; debootstrap and a Docker engine installed)
#
# `make images` runs it when BASE_IMAGE is this tag and the image is missing.
set -euo pipefail

TAG="${1:-trepang-base:bookworm}"
MIRROR="${2:-http://deb.debian.org/debian}"
PACKAGES="python3,python3-venv,tini,ca-certificates"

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
echo "make-base: debootstrap bookworm ($PACKAGES) from $MIRROR into $ROOT"
debootstrap --variant=minbase --include="$PACKAGES" bookworm "$ROOT" "$MIRROR"
# what an image needs no copy of: package lists, caches, docs, logs
chroot "$ROOT" apt-get clean
rm -rf "$ROOT"/var/lib/apt/lists/* "$ROOT"/usr/share/doc/* "$ROOT"/usr/share/man/* \
    "$ROOT"/usr/share/locale/* "$ROOT"/var/log/*.log "$ROOT"/var/cache/debconf/*-old
echo "make-base: importing $TAG"
tar -C "$ROOT" -c . | docker import --change 'CMD ["/bin/bash"]' --change 'ENV LANG=C.UTF-8' - "$TAG" >/dev/null
docker image ls "$TAG"
