# syntax=docker/dockerfile:1
# One image for every role of the service; the role is the bpp subcommand:
#
#   docker build -f deploy/Dockerfile -t bpp:latest .        # from the repository root
#   docker run --rm bpp:latest train --config configs/wahba_sac_bpp.yaml
#
# torch is the CPU build, from PyTorch's CPU wheel index (plain PyPI gives a multi-GB CUDA
# build on Linux). A CUDA learner image is the same file with torch from a CUDA index; run
# it with a GPU and BPP_LEARNER__DEVICE=cuda (README, "Deploy"):
#
#   docker build -f deploy/Dockerfile -t bpp:cuda \
#       --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu128 .
#
# Stages: `system` (Python and the Vulkan driver), `build` (a compiler; the project and the
# C++ kernels built into /opt/bpp), `runtime` (system plus /opt/bpp, no compiler, non-root).

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS system
SHELL ["/bin/bash", "-o", "pipefail", "-c"]
# SAPIEN (ManiSkill's simulator) needs a Vulkan device even headless: Mesa's lavapipe >= 24,
# from bookworm-backports, as scripts/setup_vulkan.sh installs it on a host (Debian 12's own
# 22.3 is rejected by SAPIEN). The build fails if the version is older.
# hadolint ignore=DL3008
RUN printf '%s\n' 'Types: deb' 'URIs: http://deb.debian.org/debian' 'Suites: bookworm-backports' \
        'Components: main' 'Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg' \
        > /etc/apt/sources.list.d/bookworm-backports.sources \
    && apt-get update \
    && apt-get install -y --no-install-recommends -t bookworm-backports mesa-vulkan-drivers libvulkan1 \
    && rm -rf /var/lib/apt/lists/* \
    && major="$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers | sed -e 's/^[0-9]*://' -e 's/\..*//')" \
    && test "$major" -ge 24
ENV VIRTUAL_ENV=/opt/bpp \
    PATH=/opt/bpp/bin:$PATH \
    TORCH_EXTENSIONS_DIR=/opt/bpp/kernels \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

FROM system AS build
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends g++ \
    && rm -rf /var/lib/apt/lists/*
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
WORKDIR /src
# The same packages as `make setup`: torch first, pinned, then the project with every extra.
# hadolint ignore=DL3013
RUN python -m venv /opt/bpp \
    && pip install --upgrade pip \
    && pip install --index-url "${TORCH_INDEX}" torch==2.13.0
COPY pyproject.toml README.md ./
COPY bpp ./bpp
COPY envs ./envs
COPY services ./services
# Then the C++ kernels (bpp/kernels), built once here into TORCH_EXTENSIONS_DIR with a stamp
# of their sources, flags and torch, so that no replica compiles at start-up and the runtime
# stage needs no compiler: bpp loads them read-only there. Built for this builder's vector
# unit (AVX-512, AVX2 or neither); on another CPU bpp falls back to its pure-torch paths.
# The project's own dependencies are pinned or ranged in pyproject.toml.
# hadolint ignore=DL3013
RUN pip install ".[all]" \
    && python -m bpp.kernels

FROM system AS runtime
COPY --from=build /opt/bpp /opt/bpp
# A numeric user, so that Kubernetes' runAsNonRoot can check it. /runs (the run directories)
# and /run/secrets/bpp (compose.secure.yaml's Zenoh credentials: one volume per identity,
# mounted there in its service, and in the one-shot `secrets` service at
# /run/secrets/bpp/<identity>) are its own, and so are the named volumes mounted there,
# which start as a copy of them.
RUN useradd --create-home --uid 10001 --user-group bpp \
    && mkdir -p /runs /run/secrets/bpp/router /run/secrets/bpp/learner \
        /run/secrets/bpp/actor /run/secrets/bpp/dashboard \
    && chown -R 10001:10001 /runs /run/secrets/bpp \
    && chmod -R 0700 /run/secrets/bpp
WORKDIR /app
COPY configs ./configs
USER 10001:10001
# Fails the build if the prebuilt kernels do not load here, without a compiler.
RUN python -m bpp.kernels
ENTRYPOINT ["bpp"]
CMD ["--help"]
