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
    volumes:
      - ./compose/zenoh-router.json5:/etc/zenoh/router.json5:ro
    secrets:
      - zenoh_users
      - zenoh_ca
      - zenoh_router_cert
      - zenoh_router_key
    healthcheck:
      test: ["CMD-SHELL", "wget -qO- http://localhost:8000/@/local/router >/dev/null || exit 1"]
      interval: 5s
      timeout: 3s
      retries: 10

  learner:
    build: .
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
      router:
        condition: service_healthy
    restart: on-failure

  worker:
    # Scaled with --scale worker=N: no name, no ports; ids default to <hostname>-<pid>.
    build: .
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
      router:
        condition: service_healthy
    restart: on-failure

  policy:
    build: .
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
    ports:
      - "8000:8000"
    volumes:
      - checkpoints:/checkpoints:ro
      - policy-store:/policy-store
    secrets:
      - management_token
    depends_on:
      - learner
    # Restarts until the learner's first checkpoint exists.
    restart: on-failure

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
