"""probe.netem.commands: the tc netem and iptables NFQUEUE command builders (pure), and the probe for
whether the kernel has sch_netem (root: on a real veth, leaving nothing behind)."""

from __future__ import annotations

import pytest

from probe.netem.commands import ifb_name, netem_args, netem_available, nfqueue_rules, tc_commands
from probe.netem.spec import NetemSpec


def test_tc_commands_egress():
    spec = NetemSpec(delay_ms=50, jitter_ms=10, loss=0.01, duplicate=0.005)
    assert tc_commands("veth0", "egress", spec) == [[
        "tc", "qdisc", "add", "dev", "veth0", "root", "handle", "1:", "netem", "limit", "100000", "delay",
        "50ms", "10ms", "distribution", "normal", "loss", "1%", "duplicate", "0.5%"],
        # FIFO: a pfifo child stops netem's jitter from reordering
        ["tc", "qdisc", "add", "dev", "veth0", "parent", "1:1", "pfifo", "limit", "100000"]]
    assert tc_commands("veth0", "egress", NetemSpec(delay_ms=50, jitter_ms=10, reorder=True))[1:] == []
    assert tc_commands("veth0", "egress", NetemSpec(delay_ms=20), "change") == [[
        "tc", "qdisc", "change", "dev", "veth0", "root", "handle", "1:", "netem", "limit", "100000", "delay",
        "20ms"]]
    assert tc_commands("veth0", "egress", spec, "del") == [["tc", "qdisc", "del", "dev", "veth0", "root"]]


def test_tc_commands_ingress_uses_ifb():
    cmds = tc_commands("veth-ab", "ingress", NetemSpec(delay_ms=5))
    assert cmds == [
        ["ip", "link", "add", "ifbvethab", "type", "ifb"],
        ["ip", "link", "set", "ifbvethab", "up"],
        ["tc", "qdisc", "add", "dev", "veth-ab", "handle", "ffff:", "ingress"],
        ["tc", "filter", "add", "dev", "veth-ab", "parent", "ffff:", "protocol", "all", "matchall",
         "action", "mirred", "egress", "redirect", "dev", "ifbvethab"],
        ["tc", "qdisc", "add", "dev", "ifbvethab", "root", "handle", "1:", "netem", "limit", "100000", "delay",
         "5ms"],
    ]
    assert tc_commands("veth-ab", "ingress", NetemSpec(), "del") == [
        ["tc", "qdisc", "del", "dev", "veth-ab", "ingress"], ["ip", "link", "del", "ifbvethab"]]
    with pytest.raises(Exception, match="nfqueue"):
        netem_args(NetemSpec(trace="x.csv"))
    with pytest.raises(ValueError):
        tc_commands("d", "sideways", NetemSpec())


def test_nfqueue_rules():
    ipt = ["iptables", "-w", "5", "-t", "mangle"]
    install, remove = nfqueue_rules("veth-ab", "ingress", 1234, "WTQ1234I")
    assert install == [
        [*ipt, "-N", "WTQ1234I"],
        [*ipt, "-A", "WTQ1234I", "-m", "mark", "--mark", "0x5754", "-j", "RETURN"],
        [*ipt, "-A", "WTQ1234I", "-j", "NFQUEUE", "--queue-num", "1234"],
        [*ipt, "-I", "PREROUTING", "1", "-i", "veth-ab", "-j", "WTQ1234I"],
    ]
    assert remove == [[*ipt, "-D", "PREROUTING", "-i", "veth-ab", "-j", "WTQ1234I"],
                      [*ipt, "-F", "WTQ1234I"], [*ipt, "-X", "WTQ1234I"]]
    install, _ = nfqueue_rules("veth-ab", "egress", 1, "C")
    assert install[-1] == [*ipt, "-I", "POSTROUTING", "1", "-o", "veth-ab", "-j", "C"]



def test_ifb_name_fits_the_kernel_limit():
    # an interface name has at most 15 characters (IFNAMSIZ - 1); punctuation is dropped
    assert ifb_name("veth-ab") == "ifbvethab"
    assert ifb_name("a-very-long-device-name") == "ifbaverylongdev" and len(ifb_name("x" * 40)) == 15


@pytest.mark.root
def test_netem_available_probes_and_leaves_nothing_behind(lab):
    ok, why = netem_available(lab.a.ns, lab.a.dev)
    assert isinstance(ok, bool) and (ok or why)  # a refusal says why (tc's own message)
    assert "netem" not in lab.a.run(["tc", "qdisc", "show", "dev", lab.a.dev]).stdout
    ok, why = netem_available(lab.a.ns, "nosuchdev0")
    assert not ok and why
