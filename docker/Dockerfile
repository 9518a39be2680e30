# IMMP Zoo service image (CPU). Not built here: no container engine on the development
# machine. Build from the repository root:  docker build -f docker/Dockerfile -t immp-zoo .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    IMMP_DATA_DIR=/var/lib/immp \
    IMMP_CACHE_DIR=/var/cache/immp

WORKDIR /app
# torch first, from the CPU wheel index, pinned like the project; then the project itself.
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0
COPY pyproject.toml README.md ./
COPY immp_core ./immp_core
COPY service ./service
COPY migrations ./migrations
COPY data ./data
RUN pip install '.[postgres]' \
    && useradd --system --uid 10001 --home-dir /var/lib/immp immp \
    && mkdir -p /var/lib/immp /var/cache/immp \
    && chown immp /var/lib/immp /var/cache/immp

USER immp
EXPOSE 8000
# Migrate, then serve on all interfaces of the container (the host maps the port).
CMD ["sh", "-c", "immp db upgrade && immp serve --host 0.0.0.0 --port 8000"]
