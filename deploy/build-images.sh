#!/usr/bin/env bash
# `make images`: build trepang (lean), trepang-ml (+ torch) and trepang-blueos (the BlueOS
# extension) here, from the wheelhouse and a base image, and print their sizes.
#
#   deploy/build-images.sh [VENV_PYTHON]
#
# BASE_IMAGE: python:3.11-slim-bookworm when it is here or a registry gives it; else the
# local Debian base that deploy/make-base.sh makes (trepang-base:bookworm). Set it to choose.
# IMAGES: which to build (default "trepang trepang-ml trepang-blueos").
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${1:-.venv/bin/python}"
IMAGES="${IMAGES:-trepang trepang-ml trepang-blueos}"
VERSION="$("$PY" -c 'import tomllib; print(tomllib.load(open("pyproject.toml", "rb"))["project"]["version"])')"
TORCH_IMAGE="trepang-torch:$(grep -m1 -o '"torch==[^"]*"' pyproject.toml | tr -d '"' | cut -d= -f3)"
say() { echo "[images] $*"; }
# the engine's legacy builder (no buildx here) says it is deprecated at every build
quiet_build() { docker build -q "$@" 2> >(grep -v -e 'legacy builder is deprecated' -e 'buildx' -e '^ *$' >&2) >/dev/null; }

deploy/check-engine.sh "$PY" >/dev/null

choose_base() {
    if [ -n "${BASE_IMAGE:-}" ]; then
        echo "$BASE_IMAGE"
    elif docker image inspect python:3.11-slim-bookworm >/dev/null 2>&1 \
            || timeout 120 docker pull -q python:3.11-slim-bookworm >/dev/null 2>&1; then
        echo python:3.11-slim-bookworm
    else
        echo trepang-base:bookworm
    fi
}
BASE_IMAGE="$(choose_base)"
if [ "$BASE_IMAGE" = trepang-base:bookworm ] && ! docker image inspect "$BASE_IMAGE" >/dev/null 2>&1; then
    say "no registry gives python:3.11-slim-bookworm: making the local base $BASE_IMAGE (debootstrap)"
    deploy/make-base.sh "$BASE_IMAGE"
fi
say "base image $BASE_IMAGE"

"$PY" deploy/wheelhouse.py

# The torch layer is rebuilt only when its wheels change: the image carries their list's hash,
# and sending GBs of wheels to the engine to learn that nothing changed takes minutes.
wheels_hash="$(cd deploy/wheelhouse/ml && ls -l --time-style=+ ./*.whl | awk '{print $5, $NF}' | sha256sum | cut -c1-16)"
built_hash="$(docker image inspect -f '{{index .Config.Labels "org.trepang.wheels"}}' "$TORCH_IMAGE" 2>/dev/null || true)"
built_base="$(docker image inspect -f '{{index .Config.Labels "org.trepang.base"}}' "$TORCH_IMAGE" 2>/dev/null || true)"
if [[ " $IMAGES " == *" trepang-ml "* ]] && { [ "$wheels_hash" != "$built_hash" ] || [ "$BASE_IMAGE" != "$built_base" ]; }; then
    say "building $TORCH_IMAGE from deploy/wheelhouse/ml (a few minutes)"
    quiet_build -f deploy/torch.Dockerfile --build-arg BASE_IMAGE="$BASE_IMAGE" \
        --label org.trepang.wheels="$wheels_hash" --label org.trepang.base="$BASE_IMAGE" \
        -t "$TORCH_IMAGE" deploy/wheelhouse/ml
fi

build() {  # TARGET [docker build arguments]
    local target="$1"; shift
    say "building $target:$VERSION"
    quiet_build --label org.opencontainers.image.version="$VERSION" -t "$target:$VERSION" -t "$target:latest" "$@"
}
for image in $IMAGES; do
    case "$image" in
        trepang|trepang-ml) build "$image" -f deploy/Dockerfile --target "$image" --build-arg BASE_IMAGE="$BASE_IMAGE" \
                                --build-arg TORCH_IMAGE="$TORCH_IMAGE" . ;;
        trepang-blueos) build "$image" -f deploy/blueos/Dockerfile --build-arg VERSION="$VERSION" deploy/blueos ;;
        *) echo "build-images: unknown image $image" >&2; exit 2 ;;
    esac
done
docker image ls --format 'table {{.Repository}}:{{.Tag}}\t{{.Size}}' | grep -E "^(trepang[a-z-]*):($VERSION|latest)\b|REPOSITORY" || true
