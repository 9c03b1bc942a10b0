#!/usr/bin/env bash
# Two "hosts" on one machine for tests and demos: network namespaces joined by a veth pair.
#   drs-robot (10.77.0.1): robot_io, servo, spectro     drs-gpu (10.77.0.2): perception
# Usage: scripts/netns.sh up|down|cut|restore|starve|unstarve   (needs root)
#   RATE=100kbit       rate of `starve` (tc tbf on both ends)
#   DRS_NETNS_SUFFIX=N appended to the namespace and veth names (at most 5 characters), so that
#                      two runs on one machine (e.g. two test sessions) do not share a pair
set -euo pipefail
SUFFIX=${DRS_NETNS_SUFFIX:-}
if [ ${#SUFFIX} -gt 5 ]; then echo "DRS_NETNS_SUFFIX: at most 5 characters" >&2; exit 2; fi
ROBOT=drs-robot$SUFFIX GPU=drs-gpu$SUFFIX
VROBOT=veth-robot$SUFFIX VGPU=veth-gpu$SUFFIX
case "${1:-}" in
  up)
    ip netns add $ROBOT; ip netns add $GPU
    ip link add $VROBOT type veth peer name $VGPU
    ip link set $VROBOT netns $ROBOT; ip link set $VGPU netns $GPU
    ip -n $ROBOT addr add 10.77.0.1/24 dev $VROBOT; ip -n $GPU addr add 10.77.0.2/24 dev $VGPU
    for ns in $ROBOT $GPU; do ip -n $ns link set lo up; done
    ip -n $ROBOT link set $VROBOT up; ip -n $GPU link set $VGPU up ;;
  down)
    ip netns del $ROBOT 2>/dev/null || true; ip netns del $GPU 2>/dev/null || true ;;
  cut)      # the link down, both ways
    ip -n $ROBOT link set $VROBOT down; ip -n $GPU link set $VGPU down ;;
  restore)
    ip -n $ROBOT link set $VROBOT up; ip -n $GPU link set $VGPU up ;;
  starve)   # token bucket filter on both ends, e.g. RATE=100kbit
    for pair in "$ROBOT $VROBOT" "$GPU $VGPU"; do set -- $pair
      ip netns exec "$1" tc qdisc replace dev "$2" root tbf rate "${RATE:-100kbit}" burst 1600 latency 50ms; done ;;
  unstarve)
    for pair in "$ROBOT $VROBOT" "$GPU $VGPU"; do set -- $pair
      ip netns exec "$1" tc qdisc del dev "$2" root 2>/dev/null || true; done ;;
  *) echo "usage: $0 up|down|cut|restore|starve|unstarve" >&2; exit 2 ;;
esac
