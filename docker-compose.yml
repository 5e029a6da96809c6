# docker compose up --build [--scale worker=3]: PostgreSQL, the migrations (once), the API on
# http://127.0.0.1:8000 and the workers (the distributed shape; see README "Running on several machines").
# One container alone, on SQLite: docker build -t tensor-coord . && docker run -p 8000:8000 -v tensor-coord-data:/data tensor-coord
# Variables listed without a value are passed through from your shell when set there, and left unset otherwise.
x-tensor-coord: &tensor-coord
  build: .
  image: tensor-coord:latest
  environment: &common-environment
    TENSORCOORD_DATABASE_URL: postgresql+psycopg://tensorcoord:${POSTGRES_PASSWORD:-tensorcoord}@postgres:5432/tensorcoord
    TENSORCOORD_LOG_LEVEL:
    TENSORCOORD_MAX_JOB_ATTEMPTS:
    TENSORCOORD_JOB_RETRY_AFTER:
  depends_on:
    migrate:
      condition: service_completed_successfully

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: tensorcoord
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-tensorcoord}
      POSTGRES_DB: tensorcoord
    volumes:
      - tensor-coord-postgres:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U tensorcoord -d tensorcoord"]
      interval: 2s
      timeout: 5s
      retries: 30
    restart: unless-stopped

  migrate:  # our Alembic migrations and procrastinate's schema, once, before the API and the workers start
    <<: *tensor-coord
    command: ["tensor-coord", "db", "upgrade"]
    depends_on:
      postgres:
        condition: service_healthy
    restart: "no"

  api:
    <<: *tensor-coord
    command: ["tensor-coord", "serve"]
    ports:
      - "127.0.0.1:8000:8000"
    environment:
      <<: *common-environment
      TENSORCOORD_API_KEY:
      TENSORCOORD_CORS_ORIGINS:
    restart: unless-stopped

  worker:  # docker compose up --scale worker=3
    <<: *tensor-coord
    command: ["tensor-coord", "worker"]
    environment:
      <<: *common-environment
      TENSORCOORD_MAX_CONCURRENT_JOBS:
      # LLM planner (config.planner "openai" or "azure"): read by the workers from their environment only
      OPENAI_API_KEY:
      OPENAI_BASE_URL:
      AZURE_OPENAI_ENDPOINT:
      AZURE_OPENAI_API_KEY:
      OPENAI_API_VERSION:
      TENSORCOORD_LLM_MODEL:
      TENSORCOORD_LLM_TEMPERATURE:
      TENSORCOORD_LLM_MAX_TOKENS:
      TENSORCOORD_LLM_TIMEOUT:
      TENSORCOORD_LLM_RETRIES:
      TENSORCOORD_LLM_CONCURRENCY:
    healthcheck:
      disable: true
    restart: unless-stopped

volumes:
  tensor-coord-postgres:
