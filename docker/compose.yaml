# docker compose -f docker/compose.yaml up --build
services:
  vitapes:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: vitapes:latest
    ports:
      - "127.0.0.1:8000:8000"
    environment:
      VITAPES_MAX_BATCH_SIZE: "8"
      VITAPES_MAX_DELAY_MS: "5"
      VITAPES_DRAIN_S: "20"
      # VITAPES_API_KEY: "change-me"   # protects POST/DELETE /references
    volumes:
      - vitapes-data:/data
    stop_grace_period: 30s
    restart: unless-stopped

volumes:
  vitapes-data:
