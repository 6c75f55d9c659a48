#!/bin/sh
# Two hosts on one machine: network namespaces NAME-a and NAME-b joined by a veth pair.
#
#   sudo deploy/netns-pair.sh up   [NAME] [SUBNET]   # SUBNET like 10.77.3 (a = .1, b = .2); random if omitted
#   sudo deploy/netns-pair.sh down [NAME]
#   sudo deploy/netns-pair.sh show [NAME]
#
# Then, for example:
#   sudo ip netns exec NAME-b teleop echo-server --bind 10.77.3.2:7450 &
#   sudo teleop netem --netns NAME-a --dev veth-ab --delay 50ms --jitter 5ms &
#   sudo ip netns exec NAME-a teleop probe 10.77.3.2 --udp --rate 100 --count 500
# Deleting the namespaces removes their interfaces and firewall rules with them.
set -eu

cmd=${1:-}
name=${2:-wtpair}
a="$name-a"
b="$name-b"

case "$cmd" in
up)
    subnet=${3:-}
    if [ -z "$subnet" ]; then
        # 10.R.S.0/24 with random R in 64..254, S in 0..255 (od keeps this POSIX sh)
        r=$(od -An -N2 -tu2 /dev/urandom | tr -d ' ')
        subnet="10.$((64 + r % 191)).$(( (r / 191) % 256 ))"
    fi
    if ip netns list | grep -qw "$a"; then
        echo "$a already exists; run: $0 down $name" >&2
        exit 1
    fi
    trap 'ip netns del "$a" 2>/dev/null || true; ip netns del "$b" 2>/dev/null || true' EXIT
    ip netns add "$a"
    ip netns add "$b"
    ip link add veth-ab netns "$a" type veth peer name veth-ba netns "$b"
    ip -n "$a" addr add "$subnet.1/24" dev veth-ab
    ip -n "$b" addr add "$subnet.2/24" dev veth-ba
    for ns in "$a" "$b"; do ip -n "$ns" link set lo up; done
    ip -n "$a" link set veth-ab up
    ip -n "$b" link set veth-ba up
    trap - EXIT
    echo "$a: veth-ab $subnet.1    $b: veth-ba $subnet.2"
    ;;
down)
    for ns in "$a" "$b"; do ip netns del "$ns" 2>/dev/null && echo "deleted $ns" || true; done
    ;;
show)
    for ns in "$a" "$b"; do echo "== $ns"; ip -n "$ns" -br addr 2>/dev/null || echo "(absent)"; done
    ;;
*)
    sed -n '2,12p' "$0" | sed 's/^# \{0,1\}//'
    exit 2
    ;;
esac
