# Concord in production shape: PostgreSQL + Redis + API + one worker per queue + one beat,
# all sharing the blob storage volume. Same code as `concord up`; only settings differ.
#   docker compose up --build -d
#   docker compose exec api concord admin create-key --role admin
# Scale out: `docker compose up -d --scale worker-inference=4` (see docs/SERVICE.md): a
# pseudo-label job is split into chunks of CONCORD_CHUNK_FRAMES frames and every inference
# worker takes chunks.
# GPU: `CONCORD_GPU_WORK=all docker compose --profile gpu up -d` starts worker-gpu (NVIDIA
# runtime, CUDA torch) and routes inference and training to its `gpu` queue
# (CONCORD_GPU_WORK=inference or training sends only that kind; the others keep their CPU
# workers). Every service reads the same CONCORD_GPU_WORK: the API and beat send by it.

x-concord-image: &image
  build:
    context: .
    dockerfile_inline: &dockerfile |
      FROM python:3.11-slim
      WORKDIR /srv/concord
      ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONUNBUFFERED=1
      ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
      COPY pyproject.toml README.md ./
      COPY app ./app
      COPY models ./models
      COPY worker ./worker
      COPY bench ./bench
      RUN pip install --no-cache-dir torch==2.13.0 --index-url "$$TORCH_INDEX" \
       && pip install --no-cache-dir .
  image: concord:latest

x-concord-env: &env
  CONCORD_DATABASE_URL: postgresql+psycopg://concord:concord@postgres:5432/concord
  CONCORD_BROKER_URL: redis://redis:6379/0
  CONCORD_DATA_DIR: /data
  CONCORD_STORAGE_DIR: /data/blobs
  CONCORD_HOST: 0.0.0.0
  CONCORD_PORT: "8000"
  CONCORD_TORCH_THREADS: "2"
  CONCORD_API_WORKERS: "2"
  CONCORD_LOG_LEVEL: INFO
  CONCORD_GPU_WORK: ${CONCORD_GPU_WORK:-none}

x-depends: &depends
  postgres:
    condition: service_healthy
  redis:
    condition: service_healthy

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: concord
      POSTGRES_PASSWORD: concord
      POSTGRES_DB: concord
    volumes: [pgdata:/var/lib/postgresql/data]
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U concord -d concord"]
      interval: 5s
      timeout: 3s
      retries: 20

  redis:
    image: redis:7
    # Persistence on: fewer lost messages; the reconciler covers the rest from the DB.
    command: ["redis-server", "--appendonly", "yes"]
    volumes: [redisdata:/data]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 20

  api:
    <<: *image
    command: ["concord", "serve"]  # runs migrations first
    environment: *env
    ports: ["8000:8000"]
    volumes: [blobs:/data]
    depends_on: *depends
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz')"]
      interval: 10s
      timeout: 5s
      retries: 12

  worker-inference:
    <<: *image
    command: ["concord", "worker", "--queues", "inference", "--name", "inference"]
    environment: *env
    volumes: [blobs:/data]
    depends_on:
      <<: *depends
      api: {condition: service_healthy}  # schema migrated
    healthcheck:
      test: ["CMD-SHELL", "celery -A worker.celery_app:celery_app inspect ping -d inference@$$HOSTNAME -t 5"]
      interval: 30s
      timeout: 15s
      retries: 5

  worker-gpu:
    # Inference and training on CUDA, from the `gpu` queue; only with `--profile gpu`.
    profiles: [gpu]
    build:
      context: .
      dockerfile_inline: *dockerfile
      args:
        TORCH_INDEX: https://download.pytorch.org/whl/cu128
    image: concord:gpu
    command: ["concord", "worker", "--queues", "gpu", "--name", "gpu"]
    environment:
      <<: *env
      CONCORD_DEVICE: cuda
    volumes: [blobs:/data]
    depends_on:
      <<: *depends
      api: {condition: service_healthy}
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    healthcheck:
      test: ["CMD-SHELL", "celery -A worker.celery_app:celery_app inspect ping -d gpu@$$HOSTNAME -t 5"]
      interval: 30s
      timeout: 15s
      retries: 5

  worker-training:
    <<: *image
    command: ["concord", "worker", "--queues", "training", "--name", "training"]
    environment: *env
    volumes: [blobs:/data]
    depends_on:
      <<: *depends
      api: {condition: service_healthy}
    healthcheck:
      test: ["CMD-SHELL", "celery -A worker.celery_app:celery_app inspect ping -d training@$$HOSTNAME -t 5"]
      interval: 30s
      timeout: 15s
      retries: 5

  worker-control:
    <<: *image
    # beat's reconcile and retrain-policy ticks, never stuck behind a long job
    command: ["concord", "worker", "--queues", "control", "--name", "control", "--concurrency", "1"]
    environment: *env
    volumes: [blobs:/data]
    depends_on:
      <<: *depends
      api: {condition: service_healthy}
    healthcheck:
      test: ["CMD-SHELL", "celery -A worker.celery_app:celery_app inspect ping -d control@$$HOSTNAME -t 5"]
      interval: 30s
      timeout: 15s
      retries: 5

  beat:
    <<: *image
    # Exactly one beat: never scale this service.
    command: ["concord", "beat"]
    environment: *env
    volumes: [blobs:/data]
    depends_on:
      <<: *depends
      api: {condition: service_healthy}
    deploy:
      replicas: 1
    healthcheck:
      # The schedule is a shelve: one file or .dat/.dir/.bak depending on the dbm module;
      # beat rewrites it every few minutes, so a stale one means beat stopped.
      test: ["CMD-SHELL", "find /data -maxdepth 1 -name 'celerybeat-schedule*' -mmin -10 | grep -q ."]
      interval: 30s
      timeout: 5s
      retries: 5

volumes:
  pgdata:
  redisdata:
  blobs:
