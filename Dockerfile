# Tensor-Coord service: docker build -t tensor-coord . && docker run -p 8000:8000 -v tensor-coord-data:/data tensor-coord
# (SQLite on the volume). With TENSORCOORD_DATABASE_URL=postgresql+psycopg://... the same image runs the
# distributed shape: `tensor-coord serve` (the API), `tensor-coord worker`, `tensor-coord db upgrade`; see docker-compose.yml.

# Stage 1: the wheel, with the dashboard (static/) and the migrations inside the package.
FROM python:3.11-slim AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY pyproject.toml setup.py README.md ./
COPY app ./app
COPY migrations ./migrations
COPY static ./static
RUN pip wheel --no-deps --wheel-dir /wheels .

# Stage 2: the service, installed from the wheel (not editable); no source tree in the image.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    TENSORCOORD_HOST=0.0.0.0 \
    TENSORCOORD_PORT=8000 \
    TENSORCOORD_DATABASE_URL=sqlite:////data/tensor-coord.db \
    NUMBA_CACHE_DIR=/var/cache/tensor-coord-numba

COPY --from=build /wheels /wheels
# The searches are compiled once here, into NUMBA_CACHE_DIR: numba reads a cache only from a folder it may
# write to, so the folder is given to the service's user (the installed package's own folder is not).
RUN pip install "$(ls /wheels/tensor_coord-*.whl)[postgres]" \
    && rm -rf /wheels \
    && python -c "from app.core.mapf.repair import warm_up; warm_up()" \
    && useradd --create-home --uid 10001 tensorcoord \
    && mkdir -p /data \
    && chown tensorcoord:tensorcoord /data \
    && chown -R tensorcoord:tensorcoord "$NUMBA_CACHE_DIR"

USER tensorcoord
WORKDIR /home/tensorcoord
VOLUME ["/data"]
EXPOSE 8000

HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=4)"]

CMD ["tensor-coord", "serve"]
