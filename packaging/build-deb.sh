#!/bin/sh
# Build viresad's Debian package (debian/): dpkg-buildpackage -us -uc -b on a copy of the tree
# (tracked and new files, nothing git ignores), so the tree gets no build debris.
# Usage: packaging/build-deb.sh [OUTDIR]     (OUTDIR default: dist/; prints the .deb's path last)
# Installs the missing build dependencies with `apt-get build-dep` (as root; apt-get update first).
# Exit 3, with the reason, when the tools are missing and cannot be installed.
set -eu
HERE=$(cd "$(dirname "$0")/.." && pwd)
OUT=$(mkdir -p "${1:-$HERE/dist}" && cd "${1:-$HERE/dist}" && pwd)
export DEBIAN_FRONTEND=noninteractive LC_ALL=C.UTF-8
log() { echo "build-deb: $*" >&2; }

for t in dpkg-buildpackage dpkg-checkbuilddeps apt-get tar; do
  command -v $t >/dev/null 2>&1 || { log "missing $t (Debian/Ubuntu: apt-get install dpkg-dev)"; exit 3; }
done
if ! (cd "$HERE" && dpkg-checkbuilddeps) >/dev/null 2>&1; then
  [ "$(id -u)" = 0 ] || { log "$(cd "$HERE" && dpkg-checkbuilddeps 2>&1); run as root to install"; exit 3; }
  log "installing the build dependencies of debian/control"
  apt-get update -qq && apt-get build-dep -y -qq --no-install-recommends "$HERE/" >/dev/null \
    || { log "apt-get build-dep failed"; exit 3; }
fi

VERSION=$(cd "$HERE" && dpkg-parsechangelog -S Version)
UPSTREAM=$(sed -n 's/^version = "\(.*\)"$/\1/p' "$HERE/pyproject.toml")
[ "$VERSION" = "$UPSTREAM" ] \
  || { log "debian/changelog says $VERSION, pyproject.toml $UPSTREAM: add a changelog entry (dch -v)"; exit 1; }
WORK=$(mktemp -d "${TMPDIR:-/tmp}/viresad-deb.XXXXXX")
trap 'rm -rf "$WORK"' EXIT
SRC=$WORK/viresad-$VERSION
mkdir -p "$SRC"
if [ -d "$HERE/.git" ] && command -v git >/dev/null 2>&1; then
  # tracked + untracked-but-not-ignored files of the working tree (a deleted file is skipped)
  (cd "$HERE" && git ls-files -z --cached --others --exclude-standard \
     | tar --null --ignore-failed-read -T - -cf - 2>/dev/null) | tar -C "$SRC" -xf -
else
  (cd "$HERE" && tar --exclude=.git --exclude=.venv --exclude=dist --exclude=build \
     --exclude='*.egg-info' --exclude=__pycache__ -cf - .) | tar -C "$SRC" -xf -
fi
# Debian's own python3 (a pyenv or venv python3 earlier on PATH has none of dh-python's modules)
(cd "$SRC" && PATH=/usr/sbin:/usr/bin:/sbin:/bin dpkg-buildpackage -us -uc -b) >"$WORK/build.log" 2>&1 \
  || { tail -40 "$WORK/build.log" >&2; log "dpkg-buildpackage failed"; exit 1; }
DEB=viresad_${VERSION}_all.deb
cp "$WORK/$DEB" "$OUT/$DEB"
log "built $OUT/$DEB ($(du -k "$OUT/$DEB" | cut -f1) KiB)"
echo "$OUT/$DEB"
