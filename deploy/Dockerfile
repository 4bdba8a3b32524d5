# Trepang's container images, built from the repository root (`make images`):
#
#   trepang     the lean image: every service that runs no neural network (no torch)
#   trepang-ml  the same plus torch and torchvision (the detector; CUDA-capable)
#
# No stage reads a package index: the wheels come from deploy/wheelhouse/ (deploy/wheelhouse.py,
# the versions of deploy/constraints.txt) and torch from the trepang-torch image
# (deploy/torch.Dockerfile). BASE_IMAGE is python:3.11-slim where a registry is reachable, or
# the local Debian bookworm base that deploy/make-base.sh makes.
#
# Layers: runtime (user, tini) | dependency wheels | [torch] | Trepang's source, so a
# change of the source rebuilds only the last, small layer.

ARG BASE_IMAGE=python:3.11-slim-bookworm
ARG TORCH_IMAGE=trepang-torch:2.14.1

# ---------------------------------------------------------------- runtime: user, tini
FROM ${BASE_IMAGE} AS runtime
# python:3.11-slim has no tini (apt gets it); the local base has it already, and no index.
RUN set -eu; \
    if ! command -v tini >/dev/null; then \
        apt-get update; apt-get install -y --no-install-recommends tini; rm -rf /var/lib/apt/lists/*; \
    fi; \
    groupadd --gid 1000 trepang; \
    useradd --uid 1000 --gid trepang --home-dir /var/lib/trepang --no-create-home --shell /usr/sbin/nologin trepang; \
    mkdir -p /var/lib/trepang/recordings; \
    chown -R trepang:trepang /var/lib/trepang
ENV PATH=/opt/trepang/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    TREPANG_STATE_DIR=/var/lib/trepang \
    TREPANG_HEALTH_DIR=/tmp/trepang-health
WORKDIR /var/lib/trepang
# The health of the service in the container: its liveliness token, asked over the bus
# (each process writes its bus identity into $TREPANG_HEALTH_DIR once its token is declared; a
# check that starts before that waits for it, up to 25 s, so a slow start is seen at once).
HEALTHCHECK --interval=10s --timeout=30s --start-period=60s --retries=3 \
    CMD ["python3", "-m", "shared.health", "--timeout", "25"]
ENTRYPOINT ["tini", "-g", "--", "trepang"]
CMD ["--help"]

# ---------------------------------------------------------------- the dependencies (lean wheels)
FROM ${BASE_IMAGE} AS lean-deps
COPY deploy/wheelhouse/lean/ /wheels/
COPY pyproject.toml deploy/constraints.txt deploy/trim-venv.sh deploy/check-image.py /build/
RUN set -eu; \
    python3 -c "import tomllib; print('\\n'.join(tomllib.load(open('/build/pyproject.toml', 'rb'))['project']['dependencies']))" \
        > /build/requirements.txt; \
    python3 -m venv /opt/trepang/venv; \
    /opt/trepang/venv/bin/pip install --quiet --no-index --find-links /wheels --disable-pip-version-check \
        -c /build/constraints.txt -r /build/requirements.txt; \
    /opt/trepang/venv/bin/pip check

# ---------------------------------------------------------------- Trepang itself, as a wheel
FROM lean-deps AS build
COPY . /src/
# --no-compile: the final stage compiles it where it lies (a .pyc names its source's path)
RUN set -eu; \
    /opt/trepang/venv/bin/pip wheel --quiet --no-deps --no-index --find-links /wheels \
        --disable-pip-version-check -w /dist /src; \
    /opt/trepang/venv/bin/pip install --quiet --no-deps --no-index --no-compile --disable-pip-version-check \
        --prefix /install /dist/*.whl

# ---------------------------------------------------------------- the dependencies, trimmed
FROM lean-deps AS lean-venv
RUN sh /build/trim-venv.sh /opt/trepang/venv

# ---------------------------------------------------------------- trepang: the lean image
FROM runtime AS trepang
COPY --from=lean-venv /opt/trepang/venv/ /opt/trepang/venv/
COPY --from=build /install/ /opt/trepang/venv/
COPY --from=lean-deps /build/check-image.py /opt/trepang/
# compiled in place; every service imports, and the lean-process rule holds: no torch here
RUN python3 /opt/trepang/check-image.py lean
USER trepang
LABEL org.opencontainers.image.title="trepang" org.opencontainers.image.licenses="Apache-2.0"
LABEL org.opencontainers.image.description="Trepang autonomy stack for small ROVs: the services without a neural network"

# ---------------------------------------------------------------- torch, from its own image
FROM ${TORCH_IMAGE} AS torch

# ---------------------------------------------------------------- trepang-ml: + torch
FROM runtime AS trepang-ml
COPY --from=lean-venv /opt/trepang/venv/ /opt/trepang/venv/
COPY --from=torch /opt/trepang/ml/ /opt/trepang/ml/
# torch's folder joins the venv's import path
RUN echo /opt/trepang/ml > "$(python3 -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')/trepang-ml.pth"
COPY --from=build /install/ /opt/trepang/venv/
COPY --from=lean-deps /build/check-image.py /opt/trepang/
RUN python3 /opt/trepang/check-image.py ml
USER trepang
LABEL org.opencontainers.image.title="trepang-ml" org.opencontainers.image.licenses="Apache-2.0"
LABEL org.opencontainers.image.description="Trepang autonomy stack for small ROVs, with torch: the detector"
