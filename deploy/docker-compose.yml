# The virtual testbed on Postgres: the service (one-shot migration, API, scheduler/worker), two
# EnergyPlus houses that drive it over HTTP like BMS gateways, and a third house behind BACnet/IP
# (the house as a BACnet device, modnn-gateway between it and the API, as at a real building).
# deploy/README.md says how to run, watch, scale and back it up.
#
#   cd deploy && cp .env.example .env   # then set the secrets in .env
#   docker compose up -d --build
#
# Settings come from the environment only: deploy/.env (never committed) feeds both the ${...}
# interpolation below and the containers' env_file; no secret is written here or in the image.
# tests/deploy/test_compose.py validates this file, and tests/deploy/test_topology.py runs these
# same commands as processes against a local Postgres; keep the commands in list form.

name: modnn-testbed

x-modnn-image: &modnn-image
  image: ${SERVICE_IMAGE:-modnn-service:local}
  build:
    context: ..
    dockerfile: Dockerfile
    args:
      TORCH_INDEX_URL: ${TORCH_INDEX_URL:-}
  init: true  # PID 1 that forwards SIGTERM and reaps the training worker's child processes

services:
  db:
    image: postgres:16-bookworm
    environment:
      POSTGRES_USER: modnn
      POSTGRES_DB: modnn
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in deploy/.env}
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U modnn -d modnn"]
      interval: 5s
      timeout: 3s
      retries: 20
      start_period: 10s
    restart: unless-stopped

  migrate:
    <<: *modnn-image
    command: ["modnn", "migrate"]
    env_file: [.env]
    environment:
      MODNN_DATABASE_URL: postgresql://modnn:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in deploy/.env}@db:5432/modnn
    depends_on:
      db:
        condition: service_healthy
    healthcheck:
      disable: true
    restart: "no"

  api:
    <<: *modnn-image
    command: ["modnn", "serve", "--host", "0.0.0.0", "--port", "8000", "--no-migrate", "--no-scheduler", "--no-access-log"]
    env_file: [.env]
    environment:
      MODNN_DATABASE_URL: postgresql://modnn:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in deploy/.env}@db:5432/modnn
      MODNN_SCHEDULER_IN_PROCESS: "false"
    depends_on:
      db:
        condition: service_healthy
      migrate:
        condition: service_completed_successfully
    expose:
      - "8000"
    # Readiness (database answers and is at the migrations' head), not only liveness: the
    # houses start once the API can take their readings.
    healthcheck:
      test: ["CMD", "python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=2).status == 200 else 1)"]
      interval: 10s
      timeout: 3s
      retries: 5
      start_period: 20s
    restart: unless-stopped

  scheduler:
    <<: *modnn-image
    command: ["modnn", "scheduler"]
    env_file: [.env]
    environment:
      MODNN_DATABASE_URL: postgresql://modnn:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in deploy/.env}@db:5432/modnn
    depends_on:
      db:
        condition: service_healthy
      migrate:
        condition: service_completed_successfully
    healthcheck:
      disable: true
    # SIGTERM hands a running training run back to the queue; give it time before SIGKILL.
    stop_grace_period: 60s
    restart: unless-stopped

  # The published port: a load balancer over every api replica (docker compose up --scale api=N).
  proxy:
    image: nginxinc/nginx-unprivileged:1.27-alpine
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    ports:
      - "${API_PORT:-8000}:8080"
    depends_on:
      api:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8080/healthz"]
      interval: 10s
      timeout: 3s
      retries: 5
    restart: unless-stopped

  # House A: Denver, seed 0 (the paper's testbed). Provisioned once; the credentials file stays on
  # the house's volume, so a restart reuses the building. --timeout 15 (the bridge's default is
  # 2 s): an API process loads a new champion (torch import, model rebuild) on the first decision
  # request after the promotion; that request took 7 s on the loaded 2-core test machine.
  provision-house-a:
    <<: *modnn-image
    command: ["modnn-bridge", "provision", "--service-url", "http://api:8000", "--admin-token-env", "MODNN_ADMIN_TOKEN", "--name", "testbed house A (Denver, seed 0)", "--timezone", "Etc/GMT+7", "--credentials", "/data/credentials.json"]
    environment:
      MODNN_ADMIN_TOKEN: ${MODNN_ADMIN_TOKEN:?set MODNN_ADMIN_TOKEN in deploy/.env}
    volumes:
      - house-a:/data
    depends_on:
      api:
        condition: service_healthy
    healthcheck:
      disable: true
    restart: "no"

  house-a:
    <<: *modnn-image
    command: ["modnn-bridge", "run", "--controller", "service", "--service-url", "http://api:8000", "--timeout", "15", "--credentials", "/data/credentials.json", "--out", "/data/out", "--weather", "usa_co_denver", "--seed", "0", "--start", "2017-06-01", "--end", "2017-08-31", "--wait-for-training"]
    volumes:
      - house-a:/data
    depends_on:
      api:
        condition: service_healthy
      provision-house-a:
        condition: service_completed_successfully
    healthcheck:
      disable: true
    restart: "no"

  # House B: Phoenix (hotter, the same standard-time offset), seed 1.
  provision-house-b:
    <<: *modnn-image
    command: ["modnn-bridge", "provision", "--service-url", "http://api:8000", "--admin-token-env", "MODNN_ADMIN_TOKEN", "--name", "testbed house B (Phoenix, seed 1)", "--timezone", "Etc/GMT+7", "--credentials", "/data/credentials.json"]
    environment:
      MODNN_ADMIN_TOKEN: ${MODNN_ADMIN_TOKEN:?set MODNN_ADMIN_TOKEN in deploy/.env}
    volumes:
      - house-b:/data
    depends_on:
      api:
        condition: service_healthy
    healthcheck:
      disable: true
    restart: "no"

  house-b:
    <<: *modnn-image
    command: ["modnn-bridge", "run", "--controller", "service", "--service-url", "http://api:8000", "--timeout", "15", "--credentials", "/data/credentials.json", "--out", "/data/out", "--weather", "usa_az_phoenix", "--seed", "1", "--start", "2017-06-01", "--end", "2017-08-31", "--wait-for-training"]
    volumes:
      - house-b:/data
    depends_on:
      api:
        condition: service_healthy
      provision-house-b:
        condition: service_completed_successfully
    healthcheck:
      disable: true
    restart: "no"

  # House C: Denver, seed 2, behind BACnet/IP. The simulated house is a BACnet device
  # (house-c-device, bound to its container's address) and modnn-gateway (house-c-gateway) reads
  # its points and writes its commands at priority 10, talking HTTP to the API like the houses
  # above (docs/bacnet.md; the mapping is deploy/gateway-house-c.toml). The device's simulation
  # waits for the gateway's acknowledgement of each interval (--bacnet-step-timeout 3600: the
  # gateway holds it while a training run is queued or running, wait_for_training in the file).
  provision-house-c:
    <<: *modnn-image
    command: ["modnn-bridge", "provision", "--service-url", "http://api:8000", "--admin-token-env", "MODNN_ADMIN_TOKEN", "--name", "testbed house C (Denver, seed 2, BACnet)", "--timezone", "Etc/GMT+7", "--credentials", "/data/credentials.json"]
    environment:
      MODNN_ADMIN_TOKEN: ${MODNN_ADMIN_TOKEN:?set MODNN_ADMIN_TOKEN in deploy/.env}
    volumes:
      - house-c:/data
    depends_on:
      api:
        condition: service_healthy
    healthcheck:
      disable: true
    restart: "no"

  house-c-device:
    <<: *modnn-image
    command: ["modnn-bridge", "run", "--controller", "bacnet", "--bacnet-address", "host:47808", "--bacnet-step-timeout", "3600", "--out", "/data/out", "--weather", "usa_co_denver", "--seed", "2", "--start", "2017-06-01", "--end", "2017-08-31"]
    volumes:
      - house-c:/data
    depends_on:
      provision-house-c:
        condition: service_completed_successfully
    healthcheck:
      disable: true
    restart: "no"

  house-c-gateway:
    <<: *modnn-image
    command: ["modnn-gateway", "run", "--config", "/etc/modnn/gateway-house-c.toml"]
    volumes:
      - house-c:/data
      - ./gateway-house-c.toml:/etc/modnn/gateway-house-c.toml:ro
    depends_on:
      api:
        condition: service_healthy
      provision-house-c:
        condition: service_completed_successfully
    healthcheck:
      disable: true
    # A gateway runs as long as its building does; SIGTERM relinquishes its commands first.
    restart: unless-stopped

volumes:
  pgdata:
  house-a:
  house-b:
  house-c:
