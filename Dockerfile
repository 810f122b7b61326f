# One image for the API (`modnn serve`), the scheduler/worker (`modnn scheduler`),
# the one-shot migration (`modnn migrate`) and the EnergyPlus bridge (`modnn-bridge`).
#
# Torch: the project pins the CPU build (torch==2.13.0). Where the default package
# index serves a CUDA build for that pin, pass your CPU wheel index at build time:
#   docker build --build-arg TORCH_INDEX_URL=<cpu wheel index> .
# No secret is baked in: tokens and the database URL come from the environment.

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS build
ARG TORCH_INDEX_URL=""
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# torch first, in its own layer: it is the large, rarely changing part
RUN if [ -n "$TORCH_INDEX_URL" ]; then \
        pip install --index-url "$TORCH_INDEX_URL" torch==2.13.0; \
    else \
        pip install torch==2.13.0; \
    fi
COPY pyproject.toml README.md ./
COPY service ./service
COPY simulator_bridge ./simulator_bridge
COPY migrations ./migrations
RUN pip install .

FROM ${PYTHON_IMAGE} AS runtime
LABEL org.opencontainers.image.title="modnn-service" \
      org.opencontainers.image.description="ModNN building-control service and EnergyPlus virtual testbed"
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    MODNN_DATABASE_URL=sqlite:////data/modnn.db
RUN groupadd --system --gid 10001 modnn \
    && useradd --system --uid 10001 --gid modnn --home-dir /data --shell /usr/sbin/nologin modnn \
    && mkdir -p /data \
    && chown modnn:modnn /data
COPY --from=build /opt/venv /opt/venv
USER 10001:10001
WORKDIR /data
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=3s --start-period=20s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2).status == 200 else 1)"]
CMD ["modnn", "serve", "--host", "0.0.0.0", "--port", "8000", "--no-migrate"]
