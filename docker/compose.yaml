# defectfix on one host: the REST service, PostgreSQL, a Dask scheduler and two workers.
#
#   echo "POSTGRES_PASSWORD=$(openssl rand -hex 16)" > docker/.env
#   docker compose -f docker/compose.yaml up -d --build
#   docker compose -f docker/compose.yaml run --rm batch defectfix batch /artifacts/maps \
#       --test-images all --scheduler tcp://scheduler:8786 --out /artifacts/batch/lot-1
#
# See docker/README.md. Every service runs as the image's non-root user (uid 10001).

name: defectfix

x-defectfix-build: &defectfix-build
  context: ..
  dockerfile: docker/Dockerfile

# What every Dask worker shares: the worker image, the artifacts (batch outputs are written by
# the workers) and the projection cache.
x-dask-worker: &dask-worker
  build:
    <<: *defectfix-build
    target: worker
  image: defectfix-worker:latest
  command: ["dask", "worker", "tcp://scheduler:8786", "--nworkers", "1", "--nthreads", "1",
            "--dashboard-address", ":8789", "--local-directory", "/tmp/dask-worker"]
  depends_on:
    scheduler:
      condition: service_healthy
  volumes:
    - artifacts:/artifacts
    - projection-cache:/cache
  healthcheck:
    test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8789/health', timeout=4)"]
    interval: 30s
    timeout: 5s
    start_period: 30s
    retries: 3
  restart: unless-stopped

services:
  api:
    build:
      <<: *defectfix-build
      target: service
    image: defectfix-service:latest
    command: ["defectfix", "serve", "--host", "0.0.0.0", "--port", "8000",
              "--database-url", "postgresql://defectfix:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in docker/.env}@db:5432/defectfix"]
    environment:
      DEFECTFIX_DATA_DIR: /data
      DEFECTFIX_ARTIFACTS_DIR: /artifacts/service
      DEFECTFIX_CACHE_DIR: /cache
      DEFECTFIX_WORKER_BACKEND: dask
      DEFECTFIX_DASK_ADDRESS: tcp://scheduler:8786
      DEFECTFIX_API_KEYS: ${DEFECTFIX_API_KEYS:-}
    ports:
      - "8000:8000"
    depends_on:
      db:
        condition: service_healthy
      scheduler:
        condition: service_healthy
    volumes:
      - service-data:/data
      - artifacts:/artifacts
      - projection-cache:/cache
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/v1/health', timeout=4)"]
      interval: 30s
      timeout: 5s
      start_period: 30s
      retries: 3
    restart: unless-stopped

  db:
    image: postgres:16-bookworm
    environment:
      POSTGRES_USER: defectfix
      POSTGRES_DB: defectfix
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in docker/.env}
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U defectfix -d defectfix"]
      interval: 10s
      timeout: 5s
      start_period: 20s
      retries: 5
    restart: unless-stopped

  scheduler:
    build:
      <<: *defectfix-build
      target: worker
    image: defectfix-worker:latest
    command: ["dask", "scheduler", "--port", "8786", "--dashboard-address", ":8787"]
    ports:  # loopback only: a Dask scheduler runs whatever code a client sends it
      - "127.0.0.1:8786:8786"
      - "127.0.0.1:8787:8787"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8787/health', timeout=4)"]
      interval: 15s
      timeout: 5s
      start_period: 20s
      retries: 3
    restart: unless-stopped

  worker-1:
    <<: *dask-worker

  worker-2:
    <<: *dask-worker

  # One-shot batch client: `docker compose run --rm batch defectfix batch ...` (see the top).
  batch:
    image: defectfix-worker:latest
    pull_policy: never  # the image the scheduler and workers build
    profiles: ["batch"]
    command: ["defectfix", "batch", "--help"]
    depends_on:
      scheduler:
        condition: service_healthy
    volumes:
      - artifacts:/artifacts
      - projection-cache:/cache
    healthcheck:
      disable: true

volumes:
  postgres-data:
  service-data:
  artifacts:
  projection-cache:
