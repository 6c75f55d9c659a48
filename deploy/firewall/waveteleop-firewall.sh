#!/bin/sh
# waveteleop: flood limits in front of the robot host's (the slave's) two ports, with iptables (the
# nf_tables backend, iptables-nft, works the same). Tested in network namespaces by
# tests/integration/test_floods.py (floods of 50 k/s at each port; figures in docs/reliability.md).
#
#   waveteleop-firewall.sh up [MASTER_ADDR]   load the rules (a chain WAVETELEOP jumped to from INPUT)
#   waveteleop-firewall.sh down               remove them
#   waveteleop-firewall.sh print [MASTER_ADDR] print them (iptables-restore format, e.g. for iptables-persistent)
#
# Environment: ZENOH_PORT (7447), ECHO_PORT (7450), IPTABLES (iptables; ip6tables for IPv6 addresses),
# RATE_HZ (1000: the master's control.rate_hz, its packets per second).
#
# With MASTER_ADDR (recommended with udp/ endpoints): only that host may reach the two ports. Measured:
# junk datagrams that reach Zenoh's UDP socket cost genuine packets even at a few thousand per second
# (65-90 % delivered with 3000/s let through per source), so nothing but the master should get there.
# Always, per source (the master's own address included: a misbehaving or spoofed one): the echo at most
# 1000 requests/s (probe.rate_hz may be up to 1000) and 2000/s from all sources together (each request
# costs the responder an HMAC), Zenoh UDP at most 3 x RATE_HZ datagrams/s, Zenoh TCP (the paired
# control link, or tls/ endpoints) at most 8 open connections and 5 new ones per second (issue 8's
# listener exhaustion held 150 idle connections from one host). A spoofed flood that carries the
# master's address is only bounded by these; with tls/ endpoints there is no UDP socket on the Zenoh
# port at all.
set -eu
ZENOH_PORT=${ZENOH_PORT:-7447}
ECHO_PORT=${ECHO_PORT:-7450}
IPTABLES=${IPTABLES:-iptables}
RATE_HZ=${RATE_HZ:-1000}
CHAIN=WAVETELEOP

rules() {
    master=${1:-}
    zlim=$((3 * RATE_HZ))
    echo "*filter"
    echo ":$CHAIN - [0:0]"
    echo "-A INPUT -j $CHAIN"
    if [ -n "$master" ]; then
        echo "-A $CHAIN -p udp -m multiport --dports $ZENOH_PORT,$ECHO_PORT ! -s $master -j DROP"
        echo "-A $CHAIN -p tcp --dport $ZENOH_PORT ! -s $master -j DROP"
    fi
    hl="-m hashlimit --hashlimit-mode srcip --hashlimit-htable-max 65536 --hashlimit-htable-expire 10000"
    echo "-A $CHAIN -p udp --dport $ECHO_PORT $hl --hashlimit-name wt-echo --hashlimit-above 1000/sec --hashlimit-burst 1000 -j DROP"
    echo "-A $CHAIN -p udp --dport $ECHO_PORT -m limit --limit 2000/sec --limit-burst 2000 -j RETURN"
    echo "-A $CHAIN -p udp --dport $ECHO_PORT -j DROP"
    echo "-A $CHAIN -p udp --dport $ZENOH_PORT $hl --hashlimit-name wt-zenoh --hashlimit-above $zlim/sec --hashlimit-burst $zlim -j DROP"
    echo "-A $CHAIN -p tcp --dport $ZENOH_PORT --syn -m connlimit --connlimit-above 8 --connlimit-mask 32 -j REJECT --reject-with tcp-reset"
    echo "-A $CHAIN -p tcp --dport $ZENOH_PORT --syn $hl --hashlimit-name wt-zsyn --hashlimit-above 5/sec --hashlimit-burst 10 -j DROP"
    echo "COMMIT"
}

down() {
    while $IPTABLES -D INPUT -j $CHAIN 2>/dev/null; do :; done
    $IPTABLES -F $CHAIN 2>/dev/null || true
    $IPTABLES -X $CHAIN 2>/dev/null || true
}

case "${1:-}" in
    up) down; rules "${2:-}" | "$IPTABLES-restore" --noflush ;;
    down) down ;;
    print) rules "${2:-}" ;;
    *) echo "usage: $0 up [MASTER_ADDR] | down | print [MASTER_ADDR]" >&2; exit 2 ;;
esac
