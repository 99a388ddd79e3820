#!/usr/bin/env bash
# Build the testbed's container images from nothing (no registry): `make images`.
#
#   scripts/build-images.sh            build what is missing, print ADAPTSLAM_*_IMAGE=... lines
#   scripts/build-images.sh --tags     only print those lines (no work)
#
# Images (tags are content hashes of their inputs, so only changed inputs rebuild):
#   adaptslam-base:<h>        debootstrap bookworm rootfs (docker/build-base.sh)
#   adaptslam-<n>-deps:<h>    base + /opt/venv of one requirement set, installed offline
#                             (docker/deps.Dockerfile; netem: docker/netem-deps.Dockerfile)
#                             inputs: base tag, Dockerfile, requirement set, requirements.lock
#   adaptslam-<n>:<h>         deps + the project wheel + entry point (docker/final.Dockerfile)
#                             inputs: deps tag, final.Dockerfile, docker/*.sh, netem_shim.py,
#                             every file of the project's Python packages + pyproject.toml
#   n = app (device + edge, no rerun/pyarrow), netem (router), eval (evaluation, with rerun).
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
declare -A DEPSFILE=([app]=deps [netem]=netem-deps [eval]=deps)
FINAL_INPUTS=(docker/final.Dockerfile docker/entrypoint.sh docker/healthcheck.sh
              docker/netem_shim.py)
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
  find "${PACKAGES[@]}" -type f ! -path '*/__pycache__/*' ! -name '*.pyc' 2>/dev/null |
    LC_ALL=C sort
  echo pyproject.toml; echo README.md
}
# The tree can change while we build (other work in progress): stage a snapshot first and
# hash the snapshot, so the tag always describes what is inside the image.
mkdir -p "$work"
stage=$(mktemp -d "$work/src.XXXXXX")
trap 'rm -rf "$stage"' EXIT
src_files | tar -c -T - | tar -C "$stage" -x
src_hash=$( (cd "$stage" && find . -type f | LC_ALL=C sort | xargs sha256sum) | sha256sum |
  cut -c1-16)

declare -A DEPS TAG
for n in "${IMAGES[@]}"; do
  h=$( { echo "$base nfq=$nfq_version"; cat "docker/${DEPSFILE[$n]}.Dockerfile" \
        "docker/requirements/${REQS[$n]}.txt" requirements.lock; } | sha256sum | cut -c1-12)
  DEPS[$n]="adaptslam-$n-deps:$h"
  h=$( { echo "${DEPS[$n]} $src_hash"; cat "${FINAL_INPUTS[@]}"; } | sha256sum | cut -c1-12)
  TAG[$n]="adaptslam-$n:$h"
done
print_tags() {
  echo "ADAPTSLAM_BASE_IMAGE=$base"
  echo "ADAPTSLAM_APP_IMAGE=${TAG[app]}"
  echo "ADAPTSLAM_NETEM_IMAGE=${TAG[netem]}"
  echo "ADAPTSLAM_EVAL_IMAGE=${TAG[eval]}"
}
if [ "${1:-}" = "--tags" ]; then print_tags; exit 0; fi
have() { docker image inspect "$1" >/dev/null 2>&1; }

missing=()
for n in "${IMAGES[@]}"; do have "${TAG[$n]}" || missing+=("$n"); done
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
  local set=$1 dir="$wheelhouse/$1" h
  h=$(cat "docker/requirements/$set.txt" requirements.lock | sha256sum | cut -c1-16)
  [ -f "$dir/.complete-$h" ] && return 0
  log "wheelhouse: downloading the '$set' set (cp311 manylinux wheels)"
  mkdir -p "$dir"
  clean_pip download -q --only-binary=:all: --python-version 3.11 --implementation cp \
    --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux_2_28_x86_64 --platform any \
    -r "docker/requirements/$set.txt" -c requirements.lock -d "$dir" ||
    die "pip download of docker/requirements/$set.txt failed"
  rm -f "$dir"/.complete-*
  touch "$dir/.complete-$h"
}

nfq_sources() {  # the netfilterqueue sdist + pinned build tools, for netem-deps.Dockerfile
  if ! ls "$wheelhouse/sdist"/[Nn]etfilter[Qq]ueue-"$nfq_version".tar.gz >/dev/null 2>&1; then
    log "wheelhouse: fetching the netfilterqueue $nfq_version source (no manylinux wheel exists)"
    mkdir -p "$wheelhouse/sdist"
    clean_pip download -q --no-binary=:all: --no-deps --no-build-isolation \
      "netfilterqueue==$nfq_version" -d "$wheelhouse/sdist" || die "pip download netfilterqueue failed"
  fi
  if ! ls "$wheelhouse/sdist/tools"/wheel-*.whl >/dev/null 2>&1; then
    # the rootfs venv's setuptools lacks bdist_wheel: pinned setuptools + wheel from the lock
    clean_pip download -q --only-binary=:all: -c requirements.lock setuptools wheel \
      -d "$wheelhouse/sdist/tools" || die "pip download setuptools/wheel failed"
  fi
}

build() {  # build TAG CONTEXT LOGNAME DOCKER-BUILD-ARGS...
  local tag=$1 ctx=$2 name=$3 s; shift 3
  log "docker build $tag (log: $work/build-$name.log)"
  s=$(date +%s)
  nice docker build --force-rm "$@" -t "$tag" "$ctx" >"$work/build-$name.log" 2>&1 ||
    { tail -20 "$work/build-$name.log" >&2; die "docker build of $tag failed"; }
  log "built $tag in $(( $(date +%s) - s )) s ($(docker image inspect -f '{{.Size}}' "$tag" |
    awk '{printf "%.0f MB", $1/1e6}'))"
  rm -rf "$ctx"
  # drop older tags of this repository (ignored when a container still uses one)
  docker images --format '{{.Repository}}:{{.Tag}}' "${tag%%:*}" | grep -vx "$tag" |
    xargs -r docker rmi >/dev/null 2>&1 || true
}

# The project as a wheel, built from the snapshot.
dist="$work/dist-$src_hash"
if ! ls "$dist"/*.whl >/dev/null 2>&1; then
  log "building the project wheel"
  rm -rf "$dist"; mkdir -p "$dist"
  clean_pip wheel -q --no-deps --no-build-isolation -w "$dist" "$stage" >"$work/wheel.log" 2>&1 ||
    die "pip wheel of the project failed (see $work/wheel.log)"
fi

for n in "${missing[@]}"; do
  if ! have "${DEPS[$n]}"; then
    set=${REQS[$n]} ctx="$work/ctx-$n-deps"
    wheel_set "$set"
    rm -rf "$ctx"; mkdir -p "$ctx/wheels" "$ctx/sdist"
    cp "docker/${DEPSFILE[$n]}.Dockerfile" "$ctx/Dockerfile"
    cp "docker/requirements/$set.txt" "$ctx/wheels/requirements.txt"
    cp -l "$wheelhouse/$set"/*.whl "$ctx/wheels/" 2>/dev/null || cp "$wheelhouse/$set"/*.whl "$ctx/wheels/"
    if [ "$n" = netem ]; then
      nfq_sources
      cp "$wheelhouse/sdist"/*.tar.gz "$ctx/sdist/"
      cp -r "$wheelhouse/sdist/tools" "$ctx/sdist/"
      echo "netfilterqueue==$nfq_version" >>"$ctx/wheels/requirements.txt"
    fi
    build "${DEPS[$n]}" "$ctx" "$n-deps" --build-arg "BASE=$base"
  fi
  ctx="$work/ctx-$n" root="$work/ctx-$n/root"
  rm -rf "$ctx"
  mkdir -p "$root/opt/venv/bin" "$root/usr/local/bin" "$root/usr/local/lib/adaptslam"
  cp docker/final.Dockerfile "$ctx/Dockerfile"
  cp docker/entrypoint.sh docker/healthcheck.sh "$root/usr/local/bin/"
  cp docker/netem_shim.py "$root/usr/local/lib/adaptslam/"
  clean_pip install -q --no-deps --no-compile --target "$root/opt/venv/lib/python3.11/site-packages" \
    "$dist"/*.whl || die "unpacking the project wheel failed"
  rm -rf "$root/opt/venv/lib/python3.11/site-packages/bin"
  printf '#!/opt/venv/bin/python\nimport sys\n\nfrom adaptslam.cli import main\n\nsys.exit(main())\n' \
    >"$root/opt/venv/bin/adaptslam"
  chmod 755 "$root/opt/venv/bin/adaptslam"
  build "${TAG[$n]}" "$ctx" "$n" --build-arg "DEPS=${DEPS[$n]}"
done
log "images ready in $(( $(date +%s) - t0 )) s"
print_tags
