#!/usr/bin/env bash
# Build the base image from nothing: debootstrap Debian bookworm (minbase) from the Debian mirror
# that this machine's apt sources name, strip apt caches, `docker import` it.
#
#   docker/build-base.sh            prints the image name (adaptslam-base:<hash>) on stdout
#   docker/build-base.sh --tag      only prints the name it would build (no work)
#
# The tag is a content hash of this script, the package list, the suite and the mirror, so the
# image is rebuilt only when one of them changes; an existing image is reused. Needs root
# (debootstrap, chroot); debootstrap is installed with apt when missing.
# Environment: DEBIAN_MIRROR (override the mirror), ADAPTSLAM_BUILD (work dir, default build/).
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
project=$(cd "$here/.." && pwd)
SUITE=bookworm
# NFQUEUE stage at run time: libnetfilter-queue1 (+ libnfnetlink0/libmnl0 pulled in).
# tini: PID 1 that forwards signals (compose also uses `init: true`).
PACKAGES=python3,python3-venv,iproute2,iptables,ca-certificates,ethtool,libnetfilter-queue1,procps,tini,iputils-ping

log() { echo "build-base: $*" >&2; }

mirror_from_apt() {
  # First Debian (not -security) URI that serves $SUITE, from deb822 .sources or one-line lists.
  local f uri
  for f in /etc/apt/sources.list.d/*.sources; do
    [ -f "$f" ] || continue
    uri=$(awk -v suite="$SUITE" '
      /^[[:space:]]*$/ { if (u != "" && s ~ ("(^| )" suite "( |$)")) { print u; exit } u=""; s=""; next }
      /^URIs:/ { u=$2 } /^Suites:/ { $1=""; s=$0 }
      END { if (u != "" && s ~ ("(^| )" suite "( |$)")) print u }' "$f" | grep -v security | head -1)
    [ -n "$uri" ] && { echo "$uri"; return; }
  done
  for f in /etc/apt/sources.list /etc/apt/sources.list.d/*.list; do
    [ -f "$f" ] || continue
    uri=$(awk -v suite="$SUITE" '$1=="deb" && $0 !~ /security/ {
      for (i=2;i<=NF;i++) if ($i ~ /^[a-z]+:\/\//) { if ($(i+1)==suite) { print $i; exit } } }' "$f")
    [ -n "$uri" ] && { echo "$uri"; return; }
  done
  echo "http://deb.debian.org/debian"
}

MIRROR=${DEBIAN_MIRROR:-$(mirror_from_apt)}
hash=$( { cat "$0"; echo "$PACKAGES $SUITE $MIRROR"; } | sha256sum | cut -c1-12)
IMAGE="adaptslam-base:$hash"
if [ "${1:-}" = "--tag" ]; then echo "$IMAGE"; exit 0; fi

if docker image inspect "$IMAGE" >/dev/null 2>&1; then
  log "$IMAGE exists (cached)"; echo "$IMAGE"; exit 0
fi
[ "$(id -u)" -eq 0 ] || { log "error: needs root (debootstrap); run as root"; exit 1; }
if ! command -v debootstrap >/dev/null 2>&1; then
  log "installing debootstrap (apt)"
  DEBIAN_FRONTEND=noninteractive apt-get install -y -q debootstrap >/dev/null 2>&1 || {
    apt-get update -q >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -q debootstrap >/dev/null; }
fi

work=${ADAPTSLAM_BUILD:-$project/build}/base
mkdir -p "$work"
rootfs="$work/rootfs-$hash"
rm -rf "$rootfs"
trap 'rm -rf "$rootfs"' EXIT
start=$(date +%s)
log "debootstrap $SUITE minbase from $MIRROR (≈1 min)"
keyring=()
[ -f /usr/share/keyrings/debian-archive-keyring.gpg ] &&
  keyring=(--keyring=/usr/share/keyrings/debian-archive-keyring.gpg)
nice debootstrap --variant=minbase "${keyring[@]}" --include="$PACKAGES" \
  "$SUITE" "$rootfs" "$MIRROR" >"$work/debootstrap.log" 2>&1 || {
  log "error: debootstrap failed; last lines of $work/debootstrap.log:"; tail -5 "$work/debootstrap.log" >&2
  exit 1; }
# Leave the image small and reproducible: no apt caches/lists, no logs, no host resolv.conf.
rm -rf "$rootfs"/var/cache/apt/* "$rootfs"/var/lib/apt/lists/* "$rootfs"/var/log/* \
  "$rootfs"/tmp/* "$rootfs"/usr/share/doc/* "$rootfs"/usr/share/man/* "$rootfs"/usr/share/locale/*
: >"$rootfs/etc/resolv.conf"
echo "adaptslam" >"$rootfs/etc/hostname"
log "importing rootfs ($(du -sh "$rootfs" | cut -f1)) as $IMAGE"
tar --numeric-owner -C "$rootfs" -c . | docker import \
  --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
  --change 'ENV LANG=C.UTF-8' \
  --change 'CMD ["/bin/bash"]' \
  --message "debootstrap $SUITE minbase ($PACKAGES) from $MIRROR" - "$IMAGE" >/dev/null
log "built $IMAGE in $(( $(date +%s) - start )) s"
echo "$IMAGE"
