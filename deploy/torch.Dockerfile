# The trepang-torch image: torch, torchvision and their CUDA libraries installed into
# /opt/trepang/ml, for deploy/Dockerfile's trepang-ml stage to copy. Built from its own
# context, deploy/wheelhouse/ml (GBs of wheels that the lean image's context leaves out):
#
#   docker build -f deploy/torch.Dockerfile --build-arg BASE_IMAGE=... -t trepang-torch:2.14.1 deploy/wheelhouse/ml
#
# Only /opt/trepang/ml is copied out of it; the wheels' layer stays here.
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}
COPY . /wheels/
RUN set -eu; \
    python3 -m venv /tmp/pip; \
    /tmp/pip/bin/pip install --quiet --no-deps --no-index --disable-pip-version-check --target /opt/trepang/ml \
        /wheels/*.whl; \
    rm -rf /tmp/pip
