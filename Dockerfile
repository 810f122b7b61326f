# One image for the API (`modnn serve`), the scheduler/worker (`modnn scheduler`),
# the one-shot migration (`modnn migrate`), the EnergyPlus bridge (`modnn-bridge`) and the
# BACnet gateway (`modnn-gateway`);
# deploy/docker-compose.yml runs each as its own service (see deploy/README.md).
#
# Torch: the project pins the CPU build (torch==2.13.0). Where the default package
# index serves a CUDA build for that pin, pass your CPU wheel index at build time:
#   docker build --build-arg TORCH_INDEX_URL=<cpu wheel index> .
# No secret is baked in: tokens and the database URL come from the environment.
# tests/deploy/test_dockerfile.py lints this file (hadolint) and checks the rules above.

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS build
ARG TORCH_INDEX_URL=""
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# Layers from the least to the most often changing: torch (the large part), then the other
# dependencies (read from pyproject.toml alone), then the project itself without dependencies,
# so a code change rebuilds only the last, small layer.
RUN if [ -n "$TORCH_INDEX_URL" ]; then \
        pip install --index-url "$TORCH_INDEX_URL" torch==2.13.0; \
    else \
        pip install torch==2.13.0; \
    fi
COPY pyproject.toml ./
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" \
        > /tmp/requirements.txt \
    && pip install -r /tmp/requirements.txt
COPY README.md ./
COPY service ./service
COPY simulator_bridge ./simulator_bridge
COPY gateway ./gateway
COPY migrations ./migrations
# Not editable: the migrations and the dashboard's static files are package data in the venv.
# pip and setuptools leave the venv afterwards: nothing installs at run time.
RUN pip install --no-deps . \
    && pip uninstall --yes setuptools wheel pip

FROM ${PYTHON_IMAGE} AS runtime
LABEL org.opencontainers.image.title="modnn-service" \
      org.opencontainers.image.description="ModNN building-control service and EnergyPlus virtual testbed"
# NUMBA_CACHE_DIR: the decision's compiled GRU kernel (service/ml/serving.py) is cached there. The venv
# is root's and read-only to the service user, whose home is the data volume: without it numba would
# write its cache into /data. /tmp is the container's own: the first champion load of a container
# compiles (~2 s), later processes of the container load the cache.
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    MPLCONFIGDIR=/tmp/matplotlib \
    NUMBA_CACHE_DIR=/tmp/numba \
    MODNN_DATABASE_URL=sqlite:////data/modnn.db
RUN groupadd --system --gid 10001 modnn \
    && useradd --system --uid 10001 --gid modnn --home-dir /data --shell /usr/sbin/nologin modnn \
    && mkdir -p /data \
    && chown modnn:modnn /data
COPY --from=build /opt/venv /opt/venv
# /data: the SQLite file when no Postgres URL is given; the bridge's credentials and outputs
# (mount a volume there; a new named volume takes this directory's owner, the modnn user).
USER 10001:10001
WORKDIR /data
EXPOSE 8000
# Liveness of `modnn serve` on its default container port; the compose file replaces it for the
# services that serve no HTTP (migrate, scheduler, bridges).
HEALTHCHECK --interval=15s --timeout=3s --start-period=20s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2).status == 200 else 1)"]
# Alone, the image serves on its embedded SQLite file (with the in-process scheduler); the compose
# file runs `modnn migrate` once and the API without the scheduler, on Postgres.
CMD ["modnn", "serve", "--host", "0.0.0.0", "--port", "8000", "--no-migrate"]
