#!/usr/bin/env bash
# Build the testbed's container images from nothing (no registry): `make images`.
#
#   scripts/build-images.sh            build what is missing, print the image names
#   scripts/build-images.sh --tags     only print ADAPTSLAM_*_IMAGE=... lines (no work)
#
# Images (tags are content hashes of their inputs, so only changed inputs rebuild):
#   adaptslam-base:<h>   debootstrap bookworm rootfs (docker/build-base.sh)
#   adaptslam-app:<h>    device + edge     (docker/requirements/app.txt, no rerun/pyarrow)
#   adaptslam-netem:<h>  the netem router  (docker/requirements/netem.txt + netfilterqueue)
#   adaptslam-eval:<h>   evaluation        (docker/requirements/evaluation.txt, with rerun)
# Inputs of <h>: the base tag, the image's Dockerfile, requirement set, requirements.lock,
# docker/entrypoint.sh, docker/healthcheck.sh and every file of the project's Python packages + pyproject.toml.
# The wheelhouse (pip download of cp311 manylinux wheels, constrained by requirements.lock)
# lives in $ADAPTSLAM_CACHE/wheelhouse (default data/wheelhouse), outside git.
set -euo pipefail
cd "$(dirname "$0")/.."
project=$(pwd)
log() { echo "build-images: $*" >&2; }
die() { echo "build-images: error: $*" >&2; exit 1; }

PACKAGES=(adaptslam slam wire sequences traces device edge netem evaluation experiments)
IMAGES=(app netem eval)
declare -A REQS=([app]=app [netem]=netem [eval]=evaluation)
cache=${ADAPTSLAM_CACHE:-$project/data}
wheelhouse="$cache/wheelhouse"
work=${ADAPTSLAM_BUILD:-$project/build}/images
host_pip=${HOST_PIP:-$project/.venv/bin/pip}
export DOCKER_BUILDKIT=0   # no buildx here; the classic builder understands FROM <local image>

command -v docker >/dev/null 2>&1 || die "docker is not installed"
docker info >/dev/null 2>&1 || die "the Docker engine is not reachable (is dockerd running?)"

base=$(docker/build-base.sh --tag)
nfq_version=$(grep -i '^netfilterqueue==' requirements.lock | cut -d= -f3 || true)
nfq_version=${nfq_version:-1.1.0}

src_files() {  # the project's own files that go into the wheel, sorted
  find "${PACKAGES[@]}" -type f ! -path '*/__pycache__/*' ! -name '*.pyc' 2>/dev/null | LC_ALL=C sort
  echo pyproject.toml; echo README.md
}
src_hash=$(src_files | xargs sha256sum | sha256sum | cut -c1-16)

image_tag() {  # image_tag NAME -> adaptslam-NAME:<hash>
  local name=$1 h
  h=$( { echo "$base $src_hash nfq=$nfq_version"; cat "docker/$name.Dockerfile" \
        "docker/requirements/${REQS[$name]}.txt" requirements.lock docker/entrypoint.sh docker/healthcheck.sh docker/netem_shim.py; } |
      sha256sum | cut -c1-12)
  echo "adaptslam-$name:$h"
}

declare -A TAG
for n in "${IMAGES[@]}"; do TAG[$n]=$(image_tag "$n"); done
print_tags() {
  echo "ADAPTSLAM_BASE_IMAGE=$base"
  echo "ADAPTSLAM_APP_IMAGE=${TAG[app]}"
  echo "ADAPTSLAM_NETEM_IMAGE=${TAG[netem]}"
  echo "ADAPTSLAM_EVAL_IMAGE=${TAG[eval]}"
}
if [ "${1:-}" = "--tags" ]; then print_tags; exit 0; fi

missing=()
for n in "${IMAGES[@]}"; do
  docker image inspect "${TAG[$n]}" >/dev/null 2>&1 || missing+=("$n")
done
if [ ${#missing[@]} -eq 0 ]; then
  log "all images up to date (cached)"; print_tags; exit 0
fi
t0=$(date +%s)
base=$(docker/build-base.sh)

# pip on the host with a clean environment: the host sets PIP_FIND_LINKS etc.
clean_pip() {
  mkdir -p "$wheelhouse/.home"
  env -i PATH=/usr/local/bin:/usr/bin:/bin HOME="$wheelhouse/.home" \
    ${PIP_CERT:+PIP_CERT=$PIP_CERT} PIP_DISABLE_PIP_VERSION_CHECK=1 "$host_pip" "$@"
}
[ -x "$host_pip" ] || die "$host_pip not found: run \`make setup\` first"

wheel_set() {  # wheel_set SET -> fills $wheelhouse/SET (cp311 manylinux wheels only)
  local set=$1 dir="$wheelhouse/$1" stamp h
  h=$(cat "docker/requirements/$set.txt" requirements.lock | sha256sum | cut -c1-16)
  stamp="$dir/.complete-$h"
  [ -f "$stamp" ] && return 0
  log "wheelhouse: downloading the '$set' set (cp311 manylinux wheels)"
  mkdir -p "$dir"
  clean_pip download -q --only-binary=:all: --python-version 3.11 --implementation cp \
    --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux_2_28_x86_64 --platform any \
    -r "docker/requirements/$set.txt" -c requirements.lock -d "$dir" ||
    die "pip download of docker/requirements/$set.txt failed"
  # the exact file list this set installs (pins from the lock, as resolved)
  rm -f "$dir"/.complete-*
  touch "$stamp"
}

stage_context() {  # stage_context NAME -> $work/ctx-NAME with Dockerfile, wheels/, dist/
  local n=$1 ctx="$work/ctx-$1" set=${REQS[$1]}
  rm -rf "$ctx"; mkdir -p "$ctx/wheels" "$ctx/dist" "$ctx/sdist"
  cp "docker/$n.Dockerfile" "$ctx/Dockerfile"
  cp docker/entrypoint.sh docker/healthcheck.sh docker/netem_shim.py "$ctx/"
  cp "docker/requirements/$set.txt" "$ctx/wheels/requirements.txt"
  cp -l "$wheelhouse/$set"/*.whl "$ctx/wheels/" 2>/dev/null || cp "$wheelhouse/$set"/*.whl "$ctx/wheels/"
  cp "$dist"/*.whl "$ctx/dist/"
  if [ "$n" = netem ]; then
    cp "$wheelhouse/sdist"/*.tar.gz "$ctx/sdist/"
    cp -r "$wheelhouse/sdist/tools" "$ctx/sdist/"
    echo "netfilterqueue==$nfq_version" >>"$ctx/wheels/requirements.txt"
  fi
}

# The project as a wheel, built from a staged copy of exactly the hashed files.
dist="$work/dist-$src_hash"
if ! ls "$dist"/*.whl >/dev/null 2>&1; then
  log "building the project wheel"
  stage="$work/src-$src_hash"; rm -rf "$stage" "$dist"; mkdir -p "$stage" "$dist"
  src_files | tar -c -T - | tar -C "$stage" -x
  clean_pip wheel -q --no-deps --no-build-isolation -w "$dist" "$stage" >"$work/wheel.log" 2>&1 ||
    die "pip wheel of the project failed"
  rm -rf "$stage"
fi

for n in "${missing[@]}"; do
  wheel_set "${REQS[$n]}"
  if [ "$n" = netem ] && ! ls "$wheelhouse/sdist"/[Nn]etfilter[Qq]ueue-"$nfq_version".tar.gz >/dev/null 2>&1; then
    log "wheelhouse: fetching the netfilterqueue $nfq_version source (no manylinux wheel exists)"
    mkdir -p "$wheelhouse/sdist"
    clean_pip download -q --no-binary=:all: --no-deps --no-build-isolation \
      "netfilterqueue==$nfq_version" -d "$wheelhouse/sdist" || die "pip download netfilterqueue failed"
  fi
  if [ "$n" = netem ] && ! ls "$wheelhouse/sdist/tools"/wheel-*.whl >/dev/null 2>&1; then
    # build tools for the sdist, pinned by the lock (the rootfs venv's setuptools lacks bdist_wheel)
    clean_pip download -q --only-binary=:all: -c requirements.lock setuptools wheel \
      -d "$wheelhouse/sdist/tools" || die "pip download setuptools/wheel failed"
  fi
  stage_context "$n"
  log "docker build ${TAG[$n]} (log: $work/build-$n.log)"
  s=$(date +%s)
  nice docker build --force-rm --build-arg "BASE=$base" -t "${TAG[$n]}" "$work/ctx-$n" \
    >"$work/build-$n.log" 2>&1 || { tail -20 "$work/build-$n.log" >&2; die "docker build of ${TAG[$n]} failed"; }
  log "built ${TAG[$n]} in $(( $(date +%s) - s )) s ($(docker image inspect -f '{{.Size}}' "${TAG[$n]}" | awk '{printf "%.0f MB", $1/1e6}'))"
  rm -rf "$work/ctx-$n"
  # drop older tags of this image (ignored when a container still uses one)
  docker images --format '{{.Repository}}:{{.Tag}}' "adaptslam-$n" | grep -vx "${TAG[$n]}" |
    xargs -r docker rmi >/dev/null 2>&1 || true
done
log "images ready in $(( $(date +%s) - t0 )) s"
print_tags
