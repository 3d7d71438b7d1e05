# One image for every role: learner, worker and policy server (docker-compose.yml).
FROM python:3.11-slim

ENV PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1
WORKDIR /app
COPY pyproject.toml constraints.txt README.md ./
COPY shared ./shared
COPY workers ./workers
COPY server ./server
COPY robot_client ./robot_client
# constraints.txt pins torch to the CPU wheel; the index URL keeps pip off the CUDA build.
RUN pip install --extra-index-url https://download.pytorch.org/whl/cpu -c constraints.txt .
ENTRYPOINT []
CMD ["deictic", "--help"]
