#!/usr/bin/env sh
# Secrets of the compose router (docs/distributed.md, "Security"): a private CA, the
# router's TLS certificate for the host name workers connect to, and one password each
# for the learner, the workers and a robot cell (docs/flywheel.md), with zenohd's users file. Writes deploy/zenoh/
# (git-ignored); run once before `docker compose up`:
#   scripts/zenoh-secrets.sh [ROUTER_HOST]      # default: router (the compose service)
set -eu
host="${1:-router}"
dir="deploy/zenoh"
mkdir -p "$dir"
umask 077
openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days 825 \
  -subj "/CN=deictic-zenoh-ca" -keyout "$dir/ca.key" -out "$dir/ca.pem" 2>/dev/null
openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes \
  -subj "/CN=$host" -keyout "$dir/router.key" -out "$dir/router.csr" 2>/dev/null
printf 'subjectAltName=DNS:%s\n' "$host" > "$dir/router.ext"
openssl x509 -req -in "$dir/router.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" \
  -CAcreateserial -days 825 -extfile "$dir/router.ext" -out "$dir/router.pem" 2>/dev/null
rm -f "$dir/router.csr" "$dir/router.ext"
openssl rand -hex 24 > "$dir/learner.password"
openssl rand -hex 24 > "$dir/worker.password"
openssl rand -hex 24 > "$dir/cell.password"
printf 'learner:%s\nworker:%s\ncell:%s\n' "$(cat "$dir/learner.password")" \
  "$(cat "$dir/worker.password")" "$(cat "$dir/cell.password")" > "$dir/users.txt"
echo "wrote $dir: ca.pem, router.pem/.key (CN=$host), learner/worker/cell passwords, users.txt"
