#!/usr/bin/env bash
# Bounds a cargo target dir that CI reuses across clones: deletes all but the newest build of
# each test or binary executable in <target>/<profile>/deps (each links libtorch and weighs
# ~0.1 GB in debug; older builds of the same test otherwise pile up), and the incremental caches.
# Usage: scripts/prune-target.sh TARGET_DIR
set -euo pipefail
target="${1:?usage: prune-target.sh TARGET_DIR}"
# A change to Cargo.toml's [profile.*] sections rebuilds every artifact under new hashes and leaves
# the old ones behind (cutting debug info once left ~35 GB of stale debug artifacts on a disk that
# then filled mid-link): the profiles' text is keyed beside the target dir, and when the key
# differs (or is missing) the profiles' dirs are emptied before the build.
key=$(awk '/^\[/ {p = /^\[profile/} p' "$(dirname "${BASH_SOURCE[0]}")/../Cargo.toml" | sha256sum | cut -c1-16)
if [ "$(cat "$target/.profiles-key" 2>/dev/null)" != "$key" ]; then
  echo "prune-target: Cargo.toml's profiles changed (key $key); emptying $target/{debug,release}"
  rm -rf "$target/debug" "$target/release"
  echo "$key" > "$target/.profiles-key"
fi
for deps in "$target"/*/deps; do
  [ -d "$deps" ] || continue
  # Executables named NAME-HASH (no extension), newest first; keep the first of each NAME.
  find "$deps" -maxdepth 1 -type f -perm -u+x ! -name '*.*' -printf '%T@ %p\n' | sort -rn | awk '{print $2}' |
    {
      declare -A seen=()
      while read -r f; do
        name="$(basename "$f")"; name="${name%-*}"
        if [ -n "${seen[$name]:-}" ]; then rm -f "$f"; else seen[$name]=1; fi
      done
    }
done
# Object files a failed link (a full disk, a kill) left behind, and the incremental caches.
find "$target" -path '*/deps/*' -name '*.rcgu.o' -delete 2>/dev/null || true
rm -rf "$target"/*/incremental
# A build from a clone at another path relinks every test binary (the packages' hashes include
# their path) before the old ones can go, so it needs room for two sets (~8 GB in debug): with
# less than 20 GB free, the remaining executables go too (they are relinked when next needed; a
# full disk made the linker die with SIGBUS mid-build).
free_kb=$(df -Pk "$target" | awk 'NR == 2 {print $4}')
if [ "${free_kb:-0}" -lt $((20 * 1024 * 1024)) ]; then
  find "$target" -maxdepth 3 -path '*/deps/*' -type f -perm -u+x ! -name '*.*' -delete 2>/dev/null || true
fi
