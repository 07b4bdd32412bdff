# relight on Docker Compose: one coordinator, N workers.
#   openssl rand -hex 32 > deploy/compose/token
#   docker compose -f deploy/compose/compose.yaml up --build --scale worker=4
# Frames land in the `relight-out` volume (see deploy/README.md).
version: "3.8"

services:
  coordinator:
    build:
      context: ../..
      dockerfile: deploy/docker/Dockerfile
    image: relight:latest
    command:
      - relight
      - serve
      - /scenes/cornell/job.toml
      - --out
      - /out
      - --listen
      - 0.0.0.0:7878
      - --token-file
      - /run/secrets/relight-token
      - --metrics
      - 0.0.0.0:9100
      - --resume
      - --quiet
    secrets:
      - relight-token
    volumes:
      - relight-out:/out
    ports:
      - "9100:9100"
    restart: on-failure

  worker:
    image: relight:latest
    depends_on:
      - coordinator
    command:
      - relight-worker
      - --coordinator
      - http://coordinator:7878
      - --token-file
      - /run/secrets/relight-token
      - --connect-timeout
      - "120"
    secrets:
      - relight-token
    restart: on-failure

secrets:
  relight-token:
    file: ./token

volumes:
  relight-out:
