# syntax=docker/dockerfile:1
#
# One image for every formation role (world, planner, leader, follower, recorder, router):
#
#   docker build -t formation-nav .
#   docker run --rm formation-nav --help
#   docker run --rm -e FORMATION_CONNECT=tcp/<router-host>:7447 formation-nav planner
#
# The role is the command (docker-compose.yml gives it per service); every flag but -v (and the
# recorder's --viewer) can also come from a FORMATION_* environment variable (see launcher/roles.py). The Zenoh router of a deployment is
# the official eclipse/zenoh image (see docker-compose.yml); `formation router` exists for local use.

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

# --- build: install the project (non-editable) and its dependencies into a virtual environment ----
FROM ${PYTHON_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1
RUN python -m venv /opt/venv
WORKDIR /src
# Only what the wheel is built from (pyproject.toml names README.md as the readme).
COPY pyproject.toml README.md ./
COPY formation/ formation/
COPY protocol/ protocol/
COPY agents/ agents/
COPY planner_service/ planner_service/
COPY world_sim/ world_sim/
COPY launcher/ launcher/
RUN /opt/venv/bin/pip install . \
 && /opt/venv/bin/formation --help > /dev/null
# The compiled planning kernels, compiled once here (about a minute) into the image's own cache:
# for any x86-64 CPU (NUMBA_CPU_NAME=generic), since the image may run on another than it was
# built on; the folder is keyed by the package version and the kernels' source (formation/kernels/_cache.py).
ENV NUMBA_CACHE_DIR=/opt/numba-cache \
    NUMBA_CPU_NAME=generic
RUN /opt/venv/bin/python -m formation.warmup

# --- runtime: the virtual environment, the scenarios and a non-root user, no sources or build files --
FROM ${PYTHON_IMAGE}
LABEL org.opencontainers.image.title="formation-nav" \
      org.opencontainers.image.description="Safe formation navigation of robot teams: every role as its own process over Eclipse Zenoh" \
      org.opencontainers.image.licenses="Apache-2.0"
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    RERUN_TELEMETRY_ENABLED=false \
    MPLBACKEND=Agg \
    MPLCONFIGDIR=/tmp/matplotlib \
    NUMBA_CACHE_DIR=/opt/numba-cache \
    NUMBA_CPU_NAME=generic
# uid/gid 1000: the usual owner of a host checkout, so a bind-mounted ./runs is writable
# (docker-compose.yml lets the recorder run as another uid: FORMATION_UID / FORMATION_GID).
RUN groupadd --gid 1000 formation \
 && useradd --uid 1000 --gid formation --home-dir /app --no-create-home --shell /usr/sbin/nologin formation
COPY --from=build /opt/venv /opt/venv
# the warm cache, readable by every uid the services run as (a kernel missing from it would be
# compiled in memory by a process that cannot write there, costing that process its minute)
COPY --from=build --chmod=a+rX /opt/numba-cache /opt/numba-cache
WORKDIR /app
COPY scenarios/ /app/scenarios/
# /app/state: the world's snapshot (a named volume in docker-compose.yml takes this owner)
RUN mkdir -p /app/runs /app/state && chown formation:formation /app/runs /app/state
USER formation:formation
ENTRYPOINT ["formation"]
