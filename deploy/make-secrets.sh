#!/usr/bin/env bash
# `make secrets`: the compose secrets compose.yaml names, made once in ./secrets (or
# $TREPANG_SECRETS_DIR): the control plane's token. The folder is 0700 (only you reach the
# files); each file is readable inside it, because a compose secret is bind-mounted as it is
# and the services run as uid 1000 in their containers.
set -euo pipefail
cd "$(dirname "$0")/.."
dir="${TREPANG_SECRETS_DIR:-./secrets}"
mkdir -p "$dir"
chmod 0700 "$dir"
token="$dir/control_plane_token"
if [ -s "$token" ]; then
    echo "[secrets] $token exists: kept"
else
    (umask 022; python3 -c 'import secrets; print(secrets.token_urlsafe(32))' > "$token")
    echo "[secrets] wrote a new control-plane token to $token (the API's Bearer token: cat it when you need it)"
fi
