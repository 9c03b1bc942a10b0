#!/usr/bin/env bash
# Two "hosts" on one machine for tests and demos: network namespaces joined by a veth pair.
#   drs-robot (10.77.0.1): robot_io, servo, spectro     drs-gpu (10.77.0.2): perception
# Usage: scripts/netns.sh up|down|cut|restore|starve RATE|unstarve   (needs root)
set -euo pipefail
ROBOT=drs-robot GPU=drs-gpu
case "${1:-}" in
  up)
    ip netns add $ROBOT; ip netns add $GPU
    ip link add veth-robot type veth peer name veth-gpu
    ip link set veth-robot netns $ROBOT; ip link set veth-gpu netns $GPU
    ip -n $ROBOT addr add 10.77.0.1/24 dev veth-robot; ip -n $GPU addr add 10.77.0.2/24 dev veth-gpu
    for ns in $ROBOT $GPU; do ip -n $ns link set lo up; done
    ip -n $ROBOT link set veth-robot up; ip -n $GPU link set veth-gpu up ;;
  down)
    ip netns del $ROBOT 2>/dev/null || true; ip netns del $GPU 2>/dev/null || true ;;
  cut)      # the link down, both ways
    ip -n $ROBOT link set veth-robot down; ip -n $GPU link set veth-gpu down ;;
  restore)
    ip -n $ROBOT link set veth-robot up; ip -n $GPU link set veth-gpu up ;;
  starve)   # token bucket filter on both ends, e.g. RATE=100kbit
    for pair in "$ROBOT veth-robot" "$GPU veth-gpu"; do set -- $pair
      ip netns exec "$1" tc qdisc replace dev "$2" root tbf rate "${RATE:-100kbit}" burst 1600 latency 50ms; done ;;
  unstarve)
    for pair in "$ROBOT veth-robot" "$GPU veth-gpu"; do set -- $pair
      ip netns exec "$1" tc qdisc del dev "$2" root 2>/dev/null || true; done ;;
  *) echo "usage: $0 up|down|cut|restore|starve|unstarve" >&2; exit 2 ;;
esac
