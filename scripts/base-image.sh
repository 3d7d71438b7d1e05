#!/usr/bin/env sh
# A local python3.11 base image for hosts where no image registry answers
# (docs/deploy.md): Debian bookworm made with debootstrap, python3 and venv from
# Debian's packages, and this host's CA bundle (so pip inside a build trusts the
# same registry proxy pip trusts here). Build the project image on it with
#   docker build --build-arg BASE_IMAGE=deictic-base:bookworm .
# Usage: scripts/base-image.sh [TAG] [MIRROR]   (root; needs docker, and debootstrap, which it installs with apt-get when missing)
set -eu
tag="${1:-deictic-base:bookworm}"
mirror="${2:-http://deb.debian.org/debian}"
ca="${CA_BUNDLE:-/etc/ssl/certs/ca-certificates.crt}"
root="$(mktemp -d /tmp/deictic-rootfs.XXXXXX)"
chmod 755 "$root"  # the image's /: mktemp makes it 0700, which locks out non-root users
trap 'rm -rf "$root"' EXIT
if ! command -v debootstrap >/dev/null 2>&1; then
  # A fresh Debian host has apt but not debootstrap (root's apt-get installs it).
  DEBIAN_FRONTEND=noninteractive apt-get install -y -q debootstrap >/dev/null \
    || { apt-get update -q >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -q debootstrap >/dev/null; }
fi
debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates \
  bookworm "$root" "$mirror"
cp "$ca" "$root/etc/ssl/certs/ca-certificates.crt"
rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
tar -C "$root" -c . | docker import \
  -c 'ENV LANG=C.UTF-8 PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
  -c 'CMD ["python3"]' - "$tag"
echo "made $tag"
