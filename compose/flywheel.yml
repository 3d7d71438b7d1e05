# The flywheel at a real cell (docs/flywheel.md): the learner starts from the policy
# that serves, fine-tunes it on the cell's published episodes (and, with workers
# scaled up, on simulated ones: --cell-fraction of each batch comes from the cell),
# and pushes each version that passes its gate to the policy server, whose canary
# rolls a worse one back. The cell itself runs `deictic robot --publish` on the robot
# PC, as the `cell` user (scripts/zenoh-secrets.sh writes its password):
#   docker compose -f docker-compose.yml -f compose/flywheel.yml up --build router learner policy
services:
  learner:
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
      - --task
      - block-align
      # The policy that ships for the task (what `policy` below serves first).
      - --init-from
      - block-align
      - --lr
      - "0.0001"
      - --learning-starts
      - "10"
      - --cell-fraction
      - "0.5"
      - --push-every-cells
      - "25"
      - --gate-episodes
      - "50"
      - --gate-margin
      - "0.05"
      # Accepted cell episodes live in <out>/cell: a restart goes on from them.
      - --resume
      - --no-progress
      - --out
      - /checkpoints/flywheel-block-align
      - --publish-to
      - http://policy:8000
      - --publish-token-file
      - /run/secrets/management_token
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import os, sys, time; p = '/checkpoints/flywheel-block-align/learner.csv'; sys.exit(time.time() - os.stat(p).st_mtime > 120)"

  policy:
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
      - serve
      - --task
      - block-align
      - --host
      - 0.0.0.0
      - --port
      - "8000"
      - --token-file
      - /run/secrets/management_token
      # Pushed versions and the canary's live records persist here.
      - --store-dir
      - /policy-store
