# The service as two API replicas on one PostgreSQL 15, schema migrated by a one-shot
# service first (not run here: no container engine on the development machine;
# tests/test_deployment.py checks these invariants). From the repository root:
#   IMMP_DB_PASSWORD=... IMMP_BOOTSTRAP_ADMIN_TOKEN=$(python -c 'import secrets; print(secrets.token_urlsafe(32))') \
#   docker compose -f docker/compose.yaml up --build
# The service refuses placeholder secrets in production mode, so both must be set.
x-immp: &immp
  image: immp-zoo
  environment:
    IMMP_MODE: production
    IMMP_DATABASE_URL: postgresql+psycopg://immp:${IMMP_DB_PASSWORD:?set IMMP_DB_PASSWORD}@db:5432/immp
    # One blob folder every replica (and its job workers) reads and writes.
    IMMP_BLOB_URL: file:///var/lib/immp/blobs
    IMMP_BOOTSTRAP_ADMIN_TOKEN: ${IMMP_BOOTSTRAP_ADMIN_TOKEN:?set IMMP_BOOTSTRAP_ADMIN_TOKEN}
  volumes:
    - blobs:/var/lib/immp

services:
  db:
    image: postgres:15
    environment:
      POSTGRES_DB: immp
      POSTGRES_USER: immp
      POSTGRES_PASSWORD: ${IMMP_DB_PASSWORD:?set IMMP_DB_PASSWORD}
    volumes:
      - db-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U immp -d immp"]
      interval: 5s
      timeout: 3s
      retries: 20

  migrate:
    <<: *immp
    build:
      context: ..
      dockerfile: docker/Dockerfile
    command: ["immp", "db", "upgrade"]
    restart: "no"
    depends_on:
      db:
        condition: service_healthy

  api-1: &api
    <<: *immp
    depends_on:
      migrate:
        condition: service_completed_successfully
    ports:
      - "127.0.0.1:8001:8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz')"]
      interval: 10s
      timeout: 5s
      retries: 10

  api-2:
    <<: *api
    ports:
      - "127.0.0.1:8002:8000"

volumes:
  db-data:
  blobs:
