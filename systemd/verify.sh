#!/usr/bin/env bash
# `systemd-analyze verify` of the units in a scratch root tree (so ExecStart's
# /usr/local/bin/gelstereo need not be installed on this machine), failing on any warning; then
# `systemd-analyze security --offline=true` of each, failing above an exposure of 2.0 (skipped,
# saying so, where this systemd-analyze has no --offline: before systemd 250).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(mktemp -d)"
trap 'rm -rf "$root"' EXIT
mkdir -p "$root/usr/local/bin" "$root/etc/systemd/system" "$root/usr/lib/systemd"
printf '#!/bin/sh\n' > "$root/usr/local/bin/gelstereo"
chmod +x "$root/usr/local/bin/gelstereo"
cp -r /usr/lib/systemd/system "$root/usr/lib/systemd/"
cp "$here/gelstereo.service" "$here/gelstereo@.service" "$root/etc/systemd/system/"
out="$(systemd-analyze --root="$root" verify \
  "$root/etc/systemd/system/gelstereo.service" \
  "$root/etc/systemd/system/gelstereo@thumb.service" 2>&1)" || { echo "$out"; exit 1; }
if [ -n "$out" ]; then
  echo "$out"
  echo "systemd-analyze verify printed warnings" >&2
  exit 1
fi
echo "systemd-analyze verify: gelstereo.service and gelstereo@thumb.service are clean"

max_exposure=2.0
if ! systemd-analyze security --help 2>/dev/null | grep -q -- '--offline'; then
  echo "systemd-analyze $(systemd-analyze --version | head -1 | awk '{print $2}') has no --offline: the units' exposure was not checked (needs systemd 250 or newer)"
  exit 0
fi
for unit in gelstereo.service gelstereo@.service; do
  out="$(cd "$here" && systemd-analyze security --offline=true --no-pager "$unit" 2>&1)" || true
  level="$(printf '%s\n' "$out" | sed -n 's/.*Overall exposure level for [^:]*: \([0-9.]*\).*/\1/p')"
  if [ -z "$level" ]; then
    echo "$out"
    echo "systemd-analyze security printed no exposure level for $unit" >&2
    exit 1
  fi
  if awk -v l="$level" -v m="$max_exposure" 'BEGIN { exit !(l > m) }'; then
    printf '%s\n' "$out" | grep '✗' || true
    echo "systemd-analyze security: $unit has exposure $level, above $max_exposure" >&2
    exit 1
  fi
  echo "systemd-analyze security: $unit exposure $level (at most $max_exposure)"
done
