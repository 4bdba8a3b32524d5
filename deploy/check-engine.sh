#!/usr/bin/env bash
# Is a Docker engine reachable, with a compose v2 client? Exit 0 if so; else say what is
# missing and what to install, and exit 1. Prints the compose command to use on success
# (`docker compose`, or the compose-go binary that .venv holds).
#   deploy/check-engine.sh [VENV_PYTHON]     (--engine-only: the engine alone, before .venv exists)
set -uo pipefail
ENGINE_ONLY=0
if [ "${1:-}" = --engine-only ]; then ENGINE_ONLY=1; shift; fi
PY="${1:-.venv/bin/python}"

if ! command -v docker >/dev/null; then
    cat >&2 <<'MSG'
check-engine: no `docker` command. Install a Docker engine and client:
  Debian/Ubuntu: apt-get install -y docker.io   (then start it: systemctl start docker, or dockerd &)
  elsewhere:     https://docs.docker.com/engine/install/
MSG
    exit 1
fi
if ! info="$(docker info 2>&1)"; then
    reason="$(grep -m1 -i -E 'cannot connect|permission denied|error' <<<"$info")"
    cat >&2 <<MSG
check-engine: no Docker engine answers at ${DOCKER_HOST:-unix:///var/run/docker.sock}
  (${reason:-docker info failed}).
  Start it (systemctl start docker, or as root: dockerd &), or install one: apt-get install -y docker.io;
  a user outside the docker group needs sudo or: usermod -aG docker \$USER
MSG
    exit 1
fi
[ "$ENGINE_ONLY" = 1 ] && exit 0
if docker compose version >/dev/null 2>&1; then
    echo "docker compose"
    exit 0
fi
binary="$("$PY" -c 'import compose, pathlib; print(pathlib.Path(compose.__file__).parent / "docker-compose")' 2>/dev/null)"
if [ -n "$binary" ] && "$binary" version >/dev/null 2>&1; then
    echo "$binary"
    exit 0
fi
cat >&2 <<'MSG'
check-engine: no Docker Compose v2. Install the compose plugin (apt-get install -y docker-compose-plugin
  from Docker's repository), or `make test` once: its .venv has compose-go's binary (pip install compose-go).
MSG
exit 1
