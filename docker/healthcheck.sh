#!/bin/sh
# Container health checks (compose `healthcheck:`). Exit 0 = healthy.
#   healthcheck.sh listen PORT     a TCP socket listens on PORT (Zenoh endpoint is up)
#   healthcheck.sh proc PATTERN    a process whose command line matches PATTERN runs
#   healthcheck.sh shaped NAME...  an HTB qdisc is installed on each named network's interface
#                                  (names as in ADAPTSLAM_NETS; netem's trace shaping is on)
#   healthcheck.sh file PATH       PATH exists (a service's own readiness marker)
set -eu
what=$1; shift
case "$what" in
  listen) ss -Hltn "sport = :$1" | grep -q . ;;
  proc) pgrep -f "$1" >/dev/null ;;
  shaped)
    . /run/adaptslam/ifaces.env
    for name in "$@"; do
      var="ADAPTSLAM_IF_$(echo "$name" | tr 'a-z-' 'A-Z_')"
      eval "dev=\${$var:-}"
      [ -n "$dev" ] && tc qdisc show dev "$dev" | grep -q htb || exit 1
    done ;;
  file) test -e "$1" ;;
  *) echo "healthcheck.sh: unknown check $what" >&2; exit 2 ;;
esac
