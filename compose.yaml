# sanex on one host: the API (the only DuckDB writer) and standalone worker replicas that take
# jobs from it over HTTP. Scale the workers with `docker compose up --scale worker=4`. The API
# binds beyond loopback inside the compose network, so it needs a token, which every worker sends:
#   export SANEX_TOKEN=$(python3 -c 'import secrets; print(secrets.token_hex(32))')
#
# Profile "ray": the same API with its jobs on a Ray cluster (`--executor ray`): a Ray head, Ray
# worker replicas, and api-ray, which joins the cluster as a node without CPUs (Ray's streaming
# generators need the driver on a node: Ray Client, ray://, cannot carry them) and serves on
# 127.0.0.1:8001 with its own data volume (one DuckDB writer per file). Every Ray process needs
# the cluster's token:
#   export RAY_AUTH_TOKEN=$(python3 -c 'import secrets; print(secrets.token_hex(32))')
#   docker compose --profile ray up --scale ray-worker=4 ray-head ray-worker api-ray
name: sanex

services:
  api:
    build: .
    image: sanex:latest
    command: ["sanex", "serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/data", "--workers", "0"]
    environment:
      SANEX_TOKEN: ${SANEX_TOKEN:?export SANEX_TOKEN (see the top of compose.yaml)}
    ports:
      - "127.0.0.1:8000:8000"
    volumes:
      - data:/data
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health')"]
      interval: 10s
      timeout: 5s
      retries: 5

  worker:
    image: sanex:latest
    command: ["sanex", "worker", "--url", "http://api:8000"]
    environment:
      SANEX_TOKEN: ${SANEX_TOKEN:?export SANEX_TOKEN (see the top of compose.yaml)}
    depends_on:
      api:
        condition: service_healthy
    deploy:
      replicas: 2
    restart: unless-stopped

  ray-head:
    profiles: ["ray"]
    build:
      context: .
      dockerfile_inline: |
        FROM python:3.11-slim
        WORKDIR /app
        COPY pyproject.toml README.md ./
        COPY engine engine
        COPY evaluation evaluation
        COPY service service
        COPY storage storage
        COPY workers workers
        RUN pip install --no-cache-dir '.[ray,minari]'
        ENV SANEX_DATA_DIR=/data
    image: sanex-ray:latest
    command: ["ray", "start", "--head", "--port=6379", "--num-cpus=0", "--include-dashboard=false",
              "--disable-usage-stats", "--block"]
    environment:
      RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:-}
    shm_size: "1gb"
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 6379), 2)"]
      interval: 5s
      timeout: 5s
      retries: 12

  ray-worker:
    profiles: ["ray"]
    image: sanex-ray:latest
    command: ["ray", "start", "--address=ray-head:6379", "--disable-usage-stats", "--block"]
    environment:
      RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:-}
    shm_size: "2gb"
    depends_on:
      ray-head:
        condition: service_healthy
    deploy:
      replicas: 2
    restart: unless-stopped

  api-ray:
    profiles: ["ray"]
    image: sanex-ray:latest
    init: true
    entrypoint: ["sh", "-c", "ray start --address=ray-head:6379 --num-cpus=0 --disable-usage-stats && exec \"$$@\"",
                 "api-ray"]
    command: ["sanex", "serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/data", "--workers", "4",
              "--executor", "ray", "--ray-address", "ray-head:6379"]
    environment:
      RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:-}
      SANEX_TOKEN: ${SANEX_TOKEN:?export SANEX_TOKEN (see the top of compose.yaml)}
    ports:
      - "127.0.0.1:8001:8000"
    volumes:
      - ray-data:/data
    shm_size: "1gb"
    depends_on:
      ray-head:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health')"]
      interval: 10s
      timeout: 5s
      retries: 5

volumes:
  data:
  ray-data:
