# docker compose up --build: the service on http://127.0.0.1:8000, its SQLite database on a named volume.
# Variables listed without a value are passed through from your shell when set there, and left unset otherwise.
services:
  tensor-coord:
    build: .
    image: tensor-coord:latest
    ports:
      - "127.0.0.1:8000:8000"
    volumes:
      - tensor-coord-data:/data
    environment:
      - TENSORCOORD_API_KEY
      - TENSORCOORD_CORS_ORIGINS
      - TENSORCOORD_MAX_CONCURRENT_JOBS
      - TENSORCOORD_LOG_LEVEL
      # LLM planner (config.planner "openai" or "azure"); keys are read from the environment only
      - OPENAI_API_KEY
      - OPENAI_BASE_URL
      - AZURE_OPENAI_ENDPOINT
      - AZURE_OPENAI_API_KEY
      - OPENAI_API_VERSION
      - TENSORCOORD_LLM_MODEL
      - TENSORCOORD_LLM_TEMPERATURE
      - TENSORCOORD_LLM_MAX_TOKENS
      - TENSORCOORD_LLM_TIMEOUT
      - TENSORCOORD_LLM_RETRIES
      - TENSORCOORD_LLM_CONCURRENCY
    restart: unless-stopped

volumes:
  tensor-coord-data:
