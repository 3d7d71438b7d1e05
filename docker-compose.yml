# The actor-learner spread over containers (docs/distributed.md):
#   docker compose up --build --scale worker=8
# A Zenoh router, one learner and N workers connected to it, and the policy
# server: it starts from the learner's checkpoint on the shared volume, and the
# learner pushes every later checkpoint to it (PUT /v1/policy, hot swap). Both
# read the management token from deploy/management.token, which you create:
#   mkdir -p deploy && openssl rand -hex 32 > deploy/management.token
# Zenoh is secured (docs/distributed.md, "Security"): TLS only, every session logs in
# with a user and password, and the router's access control lets only the learner
# publish weights and control, and the workers only transitions. Make the secrets once:
#   scripts/zenoh-secrets.sh        # deploy/zenoh/: CA, router certificate, passwords
# The services run as uid 10001 (Dockerfile), so that user must read the secrets:
#   chown -R 10001:10001 deploy
# Build arguments (Dockerfile; docs/deploy.md) come from the environment, e.g. where no
# image registry answers: scripts/base-image.sh && scripts/wheelhouse.sh, then
#   DEICTIC_BASE_IMAGE=deictic-base:bookworm DEICTIC_TORCH_INDEX_URL= DEICTIC_PIP_NO_INDEX=1 \
#     docker compose -f docker-compose.yml -f compose/router-local.yml up --build
# The same file deploys as a swarm stack across hosts (docs/deploy.md, "Across
# hosts"): the deploy sections, which compose ignores, place the router, learner and
# policy server on labelled nodes, and the secrets become swarm secrets. `build` and
# `restart` are compose's; swarm skips them. depends_on is a plain list because swarm's file format
# has no conditions (and swarm no order): the learner and workers keep trying to
# connect until the router answers (shared/transport.py).
#   docker stack deploy --resolve-image never -c docker-compose.yml deictic
#   docker service scale deictic_worker=8
x-build: &build
  context: .
  args:
    BASE_IMAGE: ${DEICTIC_BASE_IMAGE:-python:3.11-slim}
    TORCH_INDEX_URL: ${DEICTIC_TORCH_INDEX_URL-https://download.pytorch.org/whl/cpu}
    WHEELHOUSE: ${DEICTIC_WHEELHOUSE:-compose/wheelhouse}
    PIP_NO_INDEX: ${DEICTIC_PIP_NO_INDEX:-0}

services:
  router:
    # Same Zenoh protocol line as the eclipse-zenoh Python package (1.x).
    image: eclipse/zenoh:1.10.2
    # The REST admin API (healthcheck) answers on the container's loopback only: it
    # is a local session, which access control does not filter.
    command:
      - --config
      - /etc/zenoh/router.json5
      - --no-multicast-scouting
      - --rest-http-port
      - 127.0.0.1:8000
    # Bind-mounted from the folder you deploy from, in swarm too: the router's node
    # needs this file at the same path (docs/deploy.md, "Across hosts").
    volumes:
      - ./compose/zenoh-router.json5:/etc/zenoh/router.json5:ro
    secrets:
      - zenoh_users
      - zenoh_ca
      - zenoh_router_cert
      - zenoh_router_key
    # zenohd's REST API, else (our router, compose/router-local.yml: no wget in that
    # image) the TLS port. One test for both: swarm appends an override's test to this
    # one instead of replacing it.
    healthcheck:
      test:
        - CMD-SHELL
        - >-
          wget -qO- http://localhost:8000/@/local/router >/dev/null 2>&1
          || python -c "import socket; socket.create_connection(('127.0.0.1', 7447), 2).close()"
      interval: 5s
      timeout: 3s
      retries: 10
    deploy:
      # Service DNS names the task itself, not a virtual IP in front of it: no IPVS
      # between the Zenoh sessions and their router (nor the learner and the server).
      endpoint_mode: dnsrr
      placement:
        constraints: ["node.labels.deictic.router == true"]
      restart_policy:
        condition: any

  learner:
    build: *build
    image: deictic:${DEICTIC_TAG:-local}
    command:
      - deictic
      - learner
      - --connect
      - tls/router:7447
      - --user
      - learner
      - --password-file
      - /run/secrets/zenoh_learner_password
      - --tls-ca
      - /run/secrets/zenoh_ca
      - --run
      - compose
      # The task's recipe (workers/recipes/block-align.deictic.toml), as for
      # `deictic train --task block-align`; `deictic recipes --task block-align` prints it.
      - --task
      - block-align
      - --checkpoint-every
      - "500"
      # A restarted learner continues from its run state (state.safetensors).
      - --resume
      - --no-progress
      - --out
      - /checkpoints/block-align
      - --publish-to
      - http://policy:8000
      - --publish-token-file
      - /run/secrets/management_token
    volumes:
      - checkpoints:/checkpoints
    secrets:
      - management_token
      - zenoh_learner_password
      - zenoh_ca
    depends_on:
      - router
    # Alive: the learner's main loop writes a learner.csv row every second, also while
    # it waits for episodes (an evaluation pauses it for a while).
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import os, sys, time; p = '/checkpoints/block-align/learner.csv'; sys.exit(time.time() - os.stat(p).st_mtime > 120)"
      interval: 15s
      timeout: 5s
      retries: 3
      start_period: 120s
    # On SIGTERM the learner writes its checkpoint, state and replay before it exits.
    stop_grace_period: 60s
    restart: on-failure
    deploy:
      placement:
        constraints: ["node.labels.deictic.learner == true"]
      # A run that is done exits 0 and stays down.
      restart_policy:
        condition: on-failure

  worker:
    # Scaled with --scale worker=N: no name, no ports; ids default to <hostname>-<pid>.
    build: *build
    image: deictic:${DEICTIC_TAG:-local}
    command:
      - deictic
      - worker
      - --connect
      - tls/router:7447
      - --user
      - worker
      - --password-file
      - /run/secrets/zenoh_worker_password
      - --tls-ca
      - /run/secrets/zenoh_ca
      - --run
      - compose
    secrets:
      - zenoh_worker_password
      - zenoh_ca
    depends_on:
      - router
    # A learner that stops (restarted, or its run done) tells its workers to stop, and
    # they exit 0: they come back and wait for the next learner.
    restart: unless-stopped
    deploy:
      # docker service scale deictic_worker=N; two use a 2-core host best (docs/deploy.md).
      replicas: 2
      # Every node unless labelled deictic.worker=false.
      placement:
        constraints: ["node.labels.deictic.worker != false"]
      restart_policy:
        condition: any

  policy:
    build: *build
    image: deictic:${DEICTIC_TAG:-local}
    command:
      - deictic
      - serve
      - --checkpoint
      - /checkpoints/block-align/checkpoint.safetensors
      - --host
      - 0.0.0.0
      - --port
      - "8000"
      - --token-file
      - /run/secrets/management_token
      # Pushed versions persist here: a restarted server serves the newest with its history.
      - --store-dir
      - /policy-store
    # On its node's own port (mode host), in swarm too: the routing mesh would publish it
    # on every node, and needs the engine's iptables rules.
    ports:
      - target: 8000
        published: ${DEICTIC_POLICY_PORT:-8000}
        mode: host
    volumes:
      - checkpoints:/checkpoints:ro
      - policy-store:/policy-store
    secrets:
      - management_token
    depends_on:
      - learner
    # Ready: the default policy serves and no part of the server has failed.
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=3)"
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 60s
    # Restarts until the learner's first checkpoint exists.
    restart: on-failure
    deploy:
      # It starts from the learner's checkpoint on the checkpoints volume, a local
      # volume of one node: label the learner's node for it too (docs/deploy.md).
      endpoint_mode: dnsrr
      placement:
        constraints: ["node.labels.deictic.policy == true"]
      restart_policy:
        condition: on-failure

volumes:
  checkpoints:
  policy-store:

secrets:
  management_token:
    file: ./deploy/management.token
  zenoh_users:
    file: ./deploy/zenoh/users.txt
  zenoh_ca:
    file: ./deploy/zenoh/ca.pem
  zenoh_router_cert:
    file: ./deploy/zenoh/router.pem
  zenoh_router_key:
    file: ./deploy/zenoh/router.key
  zenoh_learner_password:
    file: ./deploy/zenoh/learner.password
  zenoh_worker_password:
    file: ./deploy/zenoh/worker.password
