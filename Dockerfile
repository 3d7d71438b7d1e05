# One image for every role: learner, worker, policy server and, where the official
# zenohd image cannot be pulled, the Zenoh router (docker-compose.yml, docs/deploy.md).
#
# Build arguments:
#   BASE_IMAGE       any image with python3.11 and its venv module (default
#                    python:3.11-slim; scripts/base-image.sh makes one without a registry)
#   TORCH_INDEX_URL  extra index for torch's CPU wheel (default PyTorch's CPU index;
#                    empty: none, e.g. when the wheelhouse holds torch)
#   WHEELHOUSE       folder of the build context whose wheels pip prefers
#                    (default compose/wheelhouse; scripts/wheelhouse.sh fills it)
#   PIP_INDEX_URL, PIP_NO_INDEX   pip's own settings for the build (PIP_NO_INDEX=1:
#                    the wheelhouse only, no network)
#   DEICTIC_UID      the uid of the unprivileged user the services run as (10001)
ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS build
# Marks the build stage's images, none of which a service runs, for removal after a
# build (tests/compose_harness.py: under vfs each is a full copy of its file system).
LABEL org.deictic.stage=build
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG WHEELHOUSE=compose/wheelhouse
ARG PIP_INDEX_URL
ARG PIP_NO_INDEX
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
# One COPY of the whole context (.dockerignore keeps it to the sources and the
# wheelhouse): every layer is a full copy of the file system under the vfs
# storage driver, so fewer layers build much faster there.
COPY . /src
WORKDIR /src
# constraints.txt pins torch to the CPU wheel; the index (or the wheelhouse) keeps
# pip off the multi-GB CUDA build.
RUN python3 -m venv /opt/venv \
 && /opt/venv/bin/pip install --find-links "/src/${WHEELHOUSE}" \
      ${TORCH_INDEX_URL:+--extra-index-url "$TORCH_INDEX_URL"} -c constraints.txt .

# The venv alone: no wheelhouse, no sources, no pip cache in the final image.
FROM ${BASE_IMAGE}
ARG DEICTIC_UID=10001
ENV PATH=/opt/venv/bin:$PATH PYTHONUNBUFFERED=1 MPLCONFIGDIR=/tmp/matplotlib
# Named volumes start as copies of these folders, so they belong to the user too.
# (Before the venv arrives: this layer then copies the base, not the base and the venv.)
RUN useradd --uid "$DEICTIC_UID" --user-group --no-create-home --home-dir /app deictic \
 && mkdir -p /app /checkpoints /policy-store \
 && chown deictic:deictic /app /checkpoints /policy-store
COPY --from=build /opt/venv /opt/venv
USER deictic
WORKDIR /app
CMD ["deictic", "--help"]
