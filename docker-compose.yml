# The whole closed loop: `cp .env.example .env && docker compose up` (README, "Deployment").
# Scale the workers with `docker compose up --scale worker=N`; serve a local VLM with
# `docker compose --profile ollama up`. Only the API and the dashboard are published, on
# 127.0.0.1; Redis is reachable from the compose network only; the dashboard asks for the
# basic-auth password ALVA_DASHBOARD_PASSWORD. docs/deployment.md explains every part.
name: alva

x-alva: &alva
  image: alva:latest
  build:
    context: .
    target: base
    # Any Debian-based Python 3.11 image (the compose test passes one built with debootstrap).
    args: {BASE_IMAGE: "${ALVA_BASE_IMAGE:-python:3.11-slim}"}
  env_file: [{path: .env, required: false}]
  restart: unless-stopped
  stop_grace_period: 30s

services:
  redis:
    # Any image with redis-server and redis-cli on PATH (the compose test passes its own).
    image: ${ALVA_REDIS_IMAGE:-redis:7-alpine}
    # Append-only file fsynced every second on a named volume: an accepted assessment survives
    # a restart (docs/reliability.md gives the window). The tests run this same command.
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "everysec", "--save", "", "--dir", "/data"]
    volumes: [redis-data:/data]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  api:
    <<: *alva
    command: ["alva", "serve", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      ALVA_REDIS_URL: redis://redis:6379/0
    ports: ["127.0.0.1:${ALVA_PORT:-8000}:8000"]
    depends_on:
      redis: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "alva", "ready", "--url", "http://127.0.0.1:8000"]
      interval: 10s
      timeout: 6s
      retries: 30
      start_period: 10s

  worker:
    <<: *alva
    command: ["sh", "-c", "exec alva worker -n $${ALVA_WORKER_PROCESSES:-2}"]
    environment:
      ALVA_REDIS_URL: redis://redis:6379/0
    depends_on:
      redis: {condition: service_healthy}

  trainer:
    <<: *alva
    image: alva-trainer:latest
    build:
      context: .
      target: trainer
      args:
        BASE_IMAGE: "${ALVA_BASE_IMAGE:-python:3.11-slim}"
        TORCH_INDEX_URL: "${ALVA_TORCH_INDEX_URL:-https://download.pytorch.org/whl/cpu}"
    # /runs is owned by alva (uid 1000) in the image, so this volume is too (Dockerfile).
    restart: "no"
    command: ["sh", "-c", "exec alva train --evaluator alva --workspace $${ALVA_TRAIN_WORKSPACE:-PickupPutNext} --seed $${ALVA_TRAIN_SEED:-0} --steps $${ALVA_TRAIN_STEPS:-20000} --service-url http://api:8000 --runs-dir /runs --no-progress"]
    volumes: [runs:/runs]
    depends_on:
      api: {condition: service_healthy}

  dashboard:
    <<: *alva
    command: ["rq-dashboard", "--redis-url", "redis://redis:6379/0", "--bind", "0.0.0.0", "--port", "9181"]
    # HTTP basic auth on every page (rq-dashboard reads RQ_DASHBOARD_*); no password, no start.
    environment:
      RQ_DASHBOARD_USERNAME: ${ALVA_DASHBOARD_USERNAME:-alva}
      RQ_DASHBOARD_PASSWORD: ${ALVA_DASHBOARD_PASSWORD:?set ALVA_DASHBOARD_PASSWORD in .env (the dashboard's basic-auth password)}
    ports: ["127.0.0.1:${ALVA_DASHBOARD_PORT:-9181}:9181"]
    depends_on:
      redis: {condition: service_healthy}

  # A small open VLM served locally, so the loop runs without an API key:
  # `docker compose --profile ollama up`, with ALVA_VLM_BASE_URL=http://ollama:11434/v1.
  ollama:
    image: ollama/ollama:latest
    profiles: [ollama]
    volumes: [ollama:/root/.ollama]
    healthcheck:
      test: ["CMD", "ollama", "list"]
      interval: 10s
      timeout: 5s
      retries: 30
  ollama-pull:
    image: ollama/ollama:latest
    profiles: [ollama]
    env_file: [{path: .env, required: false}]
    environment:
      OLLAMA_HOST: http://ollama:11434
    entrypoint: ["sh", "-c", "exec ollama pull \"$${ALVA_VLM_MODEL}\""]
    depends_on:
      ollama: {condition: service_healthy}
    restart: "no"

volumes:
  redis-data:
  runs:
  ollama:
