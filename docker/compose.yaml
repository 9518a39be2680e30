# The service with PostgreSQL 16 (not run here: no container engine on the development
# machine). From the repository root:
#   IMMP_DB_PASSWORD=... IMMP_BOOTSTRAP_ADMIN_TOKEN=$(python -c 'import secrets; print(secrets.token_urlsafe(32))') \
#   docker compose -f docker/compose.yaml up --build
# The service refuses placeholder secrets in production mode, so both must be set.
services:
  db:
    image: postgres:16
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

  service:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    depends_on:
      db:
        condition: service_healthy
    environment:
      IMMP_MODE: production
      IMMP_DATABASE_URL: postgresql+psycopg://immp:${IMMP_DB_PASSWORD}@db:5432/immp
      IMMP_BOOTSTRAP_ADMIN_TOKEN: ${IMMP_BOOTSTRAP_ADMIN_TOKEN:?set IMMP_BOOTSTRAP_ADMIN_TOKEN}
    ports:
      - "127.0.0.1:8000:8000"
    volumes:
      - blobs:/var/lib/immp
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz')"]
      interval: 10s
      timeout: 5s
      retries: 10

volumes:
  db-data:
  blobs:
