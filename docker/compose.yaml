# docker compose -f docker/compose.yaml up --build
# Two replicas, each serving every model of the image's repository (/app/models: the material model,
# the default, and the grasp model), share one zero-shot gallery database in PostgreSQL (galleries
# are kept per model and version), behind nginx: HTTP and the WebSocket /stream on 8000, KServe v2
# gRPC on 8001.
# Set VITAPES_DB_PASSWORD in the environment or in an .env file beside this one.
services:
  postgres:
    # PostgreSQL 15 (as before: the data volume stays readable) with pgvector, for the HNSW index
    # of big galleries; docker.io/library/postgres:15-bookworm works too, with exact search only.
    image: docker.io/pgvector/pgvector:pg15
    environment:
      POSTGRES_USER: vitapes
      POSTGRES_DB: vitapes
      POSTGRES_PASSWORD: ${VITAPES_DB_PASSWORD:-change-me}
    volumes:
      - vitapes-db:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "vitapes", "-d", "vitapes"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  vitapes:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: vitapes:latest
    deploy:
      replicas: 2
    expose:
      - "8000"   # HTTP and the WebSocket /stream
      - "8001"   # KServe v2 gRPC (VITAPES_GRPC_PORT, the image's default)
    environment:
      VITAPES_MODEL_REPOSITORY: /app/models   # every shipped model (the image's default)
      VITAPES_DEFAULT_MODEL: vitapes-tag-synth   # answers a request that names no model
      VITAPES_MAX_BATCH_SIZE: "8"
      VITAPES_MAX_DELAY_MS: "5"
      VITAPES_DRAIN_S: "20"
      VITAPES_GALLERY_URL: postgresql://vitapes:${VITAPES_DB_PASSWORD:-change-me}@postgres:5432/vitapes
      VITAPES_GALLERY_ANN_THRESHOLD: "50000"   # from here on: pgvector's HNSW index (docs/gallery.md)
    # VITAPES_API_KEY (and VITAPES_API_KEYS during a rotation) from an env file kept out of git and
    # out of this file: docker/secrets.env, see docs/deploy.md "API keys and secrets". Without a
    # key, POST/DELETE /references answer 403 (the service binds 0.0.0.0).
    env_file:
      - path: ./secrets.env
        required: false
    depends_on:
      postgres:
        condition: service_healthy   # not required (a replica starts degraded and re-syncs), but tidier
    stop_grace_period: 30s
    restart: unless-stopped

  proxy:
    image: docker.io/library/nginx:1.27-bookworm
    ports:
      - "127.0.0.1:8000:8000"
      - "127.0.0.1:8001:8001"
    volumes:
      - ./proxy/nginx.conf:/etc/nginx/nginx.conf:ro
    depends_on:
      - vitapes
    restart: unless-stopped

volumes:
  vitapes-db:
