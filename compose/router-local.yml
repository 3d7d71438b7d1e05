# Our router instead of the official eclipse/zenoh image, for hosts where that image
# cannot be pulled (docs/deploy.md):
#   docker compose -f docker-compose.yml -f compose/router-local.yml up --build
# `deictic router` reads the same zenohd config (TLS only, usrpwd, access control) and
# the same secrets; paths here are relative to docker-compose.yml's folder.
services:
  router:
    image: deictic:${DEICTIC_TAG:-local}
    build:
      context: .
      args:
        BASE_IMAGE: ${DEICTIC_BASE_IMAGE:-python:3.11-slim}
        TORCH_INDEX_URL: ${DEICTIC_TORCH_INDEX_URL-https://download.pytorch.org/whl/cpu}
        WHEELHOUSE: ${DEICTIC_WHEELHOUSE:-compose/wheelhouse}
        PIP_NO_INDEX: ${DEICTIC_PIP_NO_INDEX:-0}
    command:
      - deictic
      - router
      - --listen
      - tls/0.0.0.0:7447
      - --zenoh-config
      - /etc/zenoh/router.json5
    # Healthy once the TLS port accepts connections (the session listens): the base
    # file's test falls back to that where zenohd's REST API is absent. No test here,
    # since swarm would append it to the base file's.
    healthcheck:
      interval: 2s
      timeout: 3s
      retries: 15
    restart: on-failure
