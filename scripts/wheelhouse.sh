#!/usr/bin/env sh
# Every wheel the image installs, torch's CPU wheel included, into a local
# wheelhouse (default compose/wheelhouse/, git-ignored), with this host's pip and
# its index settings. The image then builds with no package index at all:
#   scripts/wheelhouse.sh
#   docker build --build-arg TORCH_INDEX_URL= --build-arg PIP_NO_INDEX=1 .
# Usage (from the repository root): scripts/wheelhouse.sh [DIR]
set -eu
dir="${1:-compose/wheelhouse}"
pip="${PIP:-python3 -m pip}"
mkdir -p "$dir"
# The project's build backend too: `pip install .` in the image builds a wheel.
$pip download --only-binary :all: -c constraints.txt -d "$dir" . "setuptools>=68" wheel
rm -f "$dir"/deictic-*
echo "wrote $dir: $(ls "$dir" | wc -l) files, $(du -sh "$dir" | cut -f1)"
