#!/bin/sh
# Entry point of every testbed container: set up the data path, then exec the command.
#
# Environment (all optional):
#   ADAPTSLAM_NETS="name=CIDR ..."   networks to look up; exports ADAPTSLAM_IF_<NAME>=<iface>
#                                     (e.g. ADAPTSLAM_IF_DEVICE_NET=eth1) for each network this
#                                     container is attached to.
#   ADAPTSLAM_ROUTES="CIDR@GW ..."    routes to add (the peer subnet via the netem router);
#                                     needs NET_ADMIN. Fails loudly if a route cannot be added.
#   ADAPTSLAM_OFFLOAD_OFF="name ..."  networks (from ADAPTSLAM_NETS) whose interface gets
#                                     TSO/GSO/GRO turned off (DESIGN §5: veth offloads distort
#                                     shaping).
#   ADAPTSLAM_FORWARD=1               check that IPv4 forwarding is on (netem router).
# The resolved interface names are also written to /run/adaptslam/ifaces.env.
set -eu
say() { echo "entrypoint[$(hostname)]: $*" >&2; }
mkdir -p /run/adaptslam
: >/run/adaptslam/ifaces.env

iface_for() {  # iface_for CIDR -> interface holding the connected route of CIDR
  ip -o -4 route show "$1" | awk '{for (i=1;i<NF;i++) if ($i=="dev") {print $(i+1); exit}}'
}

for pair in ${ADAPTSLAM_NETS:-}; do
  name=${pair%%=*}; cidr=${pair#*=}
  dev=$(iface_for "$cidr")
  [ -n "$dev" ] || continue   # this container is not on that network
  var="ADAPTSLAM_IF_$(echo "$name" | tr 'a-z-' 'A-Z_')"
  export "$var=$dev"
  echo "$var=$dev" >>/run/adaptslam/ifaces.env
done

for name in ${ADAPTSLAM_OFFLOAD_OFF:-}; do
  var="ADAPTSLAM_IF_$(echo "$name" | tr 'a-z-' 'A-Z_')"
  eval "dev=\${$var:-}"
  [ -n "$dev" ] || { say "error: ADAPTSLAM_OFFLOAD_OFF names $name: not attached here"; exit 1; }
  ethtool -K "$dev" tso off gso off gro off 2>/dev/null ||
    { say "error: ethtool -K $dev tso/gso/gro off failed (NET_ADMIN?)"; exit 1; }
done

for r in ${ADAPTSLAM_ROUTES:-}; do
  cidr=${r%@*}; gw=${r#*@}
  ip route replace "$cidr" via "$gw" ||
    { say "error: ip route replace $cidr via $gw failed (NET_ADMIN?)"; exit 1; }
done

if [ "${ADAPTSLAM_FORWARD:-0}" = 1 ] && [ "$(cat /proc/sys/net/ipv4/ip_forward)" != 1 ]; then
  say "error: IPv4 forwarding is off (compose sets sysctls net.ipv4.ip_forward=1)"; exit 1
fi
[ -n "${ADAPTSLAM_NETS:-}" ] && say "interfaces: $(tr '\n' ' ' </run/adaptslam/ifaces.env)"
exec "$@"
