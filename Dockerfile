# Tensor-Coord service: docker build -t tensor-coord . && docker run -p 8000:8000 -v tensor-coord-data:/data tensor-coord
# (SQLite on the volume). With TENSORCOORD_DATABASE_URL=postgresql+psycopg://... the same image runs the
# distributed shape: `tensor-coord serve` (the API), `tensor-coord worker`, `tensor-coord db upgrade`; see docker-compose.yml.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    TENSORCOORD_HOST=0.0.0.0 \
    TENSORCOORD_PORT=8000 \
    TENSORCOORD_DATABASE_URL=sqlite:////data/tensor-coord.db

WORKDIR /opt/tensor-coord
COPY pyproject.toml README.md ./
COPY app ./app
COPY migrations ./migrations
COPY static ./static
# Installed in place: the service finds migrations/ and static/ next to the app package.
# The compiled searches are compiled once here, into the package's cache the service then reads.
RUN pip install -e '.[postgres]' \
    && python -c "from app.core.mapf.repair import warm_up; warm_up()" \
    && useradd --create-home --uid 10001 tensorcoord \
    && mkdir -p /data \
    && chown tensorcoord:tensorcoord /data

USER tensorcoord
VOLUME ["/data"]
EXPOSE 8000

HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=4)"]

CMD ["tensor-coord", "serve"]
