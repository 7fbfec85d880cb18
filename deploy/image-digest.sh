#!/usr/bin/env bash
# The digest of everything the image and its tests are built from, for "has the image been
# tested as it is?": deploy/ (but the record below), docker-compose.yml, pyproject.toml,
# tests/test_image.py and every source of a COPY in deploy/Dockerfile (read from the Dockerfile,
# so a new COPY counts without an edit here).
#
#   bash deploy/image-digest.sh          # prints the sha256 (64 hex digits)
#   bash deploy/image-digest.sh --list   # the "sha256  path" lines it is the digest of
#
# Deterministic: the files git knows or would add (tracked, plus untracked ones that are not
# ignored; outside a git checkout every file), sorted bytewise, each hashed by its content with
# its path; no time stamps, modes or owners. scripts/test.sh --image writes it to
# deploy/image-tested.sha256 after the image tests pass; .ci/run builds and tests the image
# when it differs from that record.
set -euo pipefail
cd "$(dirname "$0")/.."
RECORD=deploy/image-tested.sha256

inputs=(deploy docker-compose.yml pyproject.toml tests/test_image.py)
# COPY [--flag...] SRC... DEST: every SRC
while read -r -a words; do
  srcs=()
  for w in "${words[@]:1}"; do
    case $w in --*) ;; *) srcs+=("$w") ;; esac
  done
  unset 'srcs[${#srcs[@]}-1]'
  inputs+=("${srcs[@]}")
done < <(grep -E '^[[:space:]]*(COPY|ADD)[[:space:]]' deploy/Dockerfile)

list_files() {
  if git rev-parse --is-inside-work-tree >/dev/null 2>&1; then
    git ls-files -z --cached --others --exclude-standard -- "${inputs[@]}"
  else
    local existing=()
    for i in "${inputs[@]}"; do [ -e "$i" ] && existing+=("$i"); done
    find "${existing[@]}" -type f -not -path '*/__pycache__/*' -not -name '*.pyc' -print0
  fi
}

lines=$(list_files | LC_ALL=C sort -z -u | while IFS= read -r -d '' f; do
  # a tracked file deleted in the work tree is not part of what is built
  [ "$f" = "$RECORD" ] || [ ! -f "$f" ] || printf '%s  %s\n' "$(sha256sum <"$f" | cut -d' ' -f1)" "$f"
done)
if [ "${1:-}" = --list ]; then
  printf '%s\n' "$lines"
else
  printf '%s\n' "$lines" | sha256sum | cut -d' ' -f1
fi
