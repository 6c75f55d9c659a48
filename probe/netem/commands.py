"""The injector's command builders, pure and unit-tested: ``tc netem`` (egress on the device, ingress
on an IFB fed by a mirred redirect; a ``pfifo`` child when FIFO is asked for, which stops netem's
jitter from reordering), the iptables NFQUEUE rules, and the probe for whether ``sch_netem`` exists."""

from __future__ import annotations

import re
import shlex
import subprocess

from probe.netem.spec import InjectorError, NetemSpec

CHAIN_PREFIX = "WTQ"
PART_PREFIX = "WTPART"
DUP_MARK = 0x5754  # packets re-sent by the worker carry this fwmark and skip the queue
DIRECTIONS = ("egress", "ingress")


def netem_args(spec: NetemSpec) -> list[str]:
    """The ``netem ...`` option list for a constant/jitter spec (trace replay is NFQUEUE-only).

    Parameters
    ----------
    spec : NetemSpec
        The impairment.

    Returns
    -------
    list of str

    Raises
    ------
    InjectorError
        A trace spec.
    """
    if spec.trace:
        raise InjectorError("trace replay needs the nfqueue backend")
    args = ["netem", "limit", "100000", "delay", f"{spec.delay_ms:g}ms"]
    if spec.jitter_ms > 0:
        args += [f"{spec.jitter_ms:g}ms", "distribution", "normal"]
    if spec.loss > 0:
        args += ["loss", f"{spec.loss * 100:g}%"]
    if spec.duplicate > 0:
        args += ["duplicate", f"{spec.duplicate * 100:g}%"]
    return args


def ifb_name(dev: str) -> str:
    """The IFB device an ingress impairment of the device ``dev`` goes through: ``ifb`` + the alphanumerics of
    ``dev``, at most 15 characters (IFNAMSIZ)."""
    return ("ifb" + re.sub(r"[^A-Za-z0-9]", "", dev))[:15]


def tc_commands(dev: str, direction: str, spec: NetemSpec, action: str = "add") -> list[list[str]]:
    """The commands that install (``add``), retune (``change``) or remove (``del``) netem.

    Parameters
    ----------
    dev : str
        The device.
    direction : str
        ``egress`` (on the device) or ``ingress`` (on an IFB fed by a mirred redirect).
    spec : NetemSpec
        The impairment (a ``pfifo`` child keeps FIFO order when jitter is on and ``reorder`` is not).
    action : str
        ``add``, ``change`` or ``del``.

    Returns
    -------
    list of list of str
        Argument vectors, in order.

    Raises
    ------
    ValueError
        A bad direction or action.
    """
    if direction not in DIRECTIONS:
        raise ValueError(f"direction must be egress or ingress, not {direction!r}")
    if action not in ("add", "change", "del"):
        raise ValueError(action)
    # netem's own queue (tfifo) sorts by send time, so its jitter reorders; a pfifo child keeps FIFO
    # order (netem documentation, "reordering"), which is what a real path does
    fifo = [] if spec.reorder or spec.jitter_ms == 0 else None
    if direction == "egress":
        if action == "del":
            return [["tc", "qdisc", "del", "dev", dev, "root"]]
        cmds = [["tc", "qdisc", action, "dev", dev, "root", "handle", "1:", *netem_args(spec)]]
        if fifo is None and action == "add":
            cmds.append(["tc", "qdisc", "add", "dev", dev, "parent", "1:1", "pfifo", "limit", "100000"])
        return cmds
    ifb = ifb_name(dev)
    if action == "del":
        return [["tc", "qdisc", "del", "dev", dev, "ingress"], ["ip", "link", "del", ifb]]
    if action == "change":
        return [["tc", "qdisc", "change", "dev", ifb, "root", "handle", "1:", *netem_args(spec)]]
    child = ([["tc", "qdisc", "add", "dev", ifb, "parent", "1:1", "pfifo", "limit", "100000"]]
             if fifo is None else [])
    return [
        ["ip", "link", "add", ifb, "type", "ifb"],
        ["ip", "link", "set", ifb, "up"],
        ["tc", "qdisc", "add", "dev", dev, "handle", "ffff:", "ingress"],
        ["tc", "filter", "add", "dev", dev, "parent", "ffff:", "protocol", "all", "matchall",
         "action", "mirred", "egress", "redirect", "dev", ifb],
        ["tc", "qdisc", "add", "dev", ifb, "root", "handle", "1:", *netem_args(spec)],
        *child,
    ]


# ---------------------------------------------------------------- iptables rules (command building)


def nfqueue_rules(dev: str, direction: str, queue: int, chain: str
                  ) -> tuple[list[list[str]], list[list[str]]]:
    """The iptables commands of the NFQUEUE backend.

    Parameters
    ----------
    dev : str
        The device.
    direction : str
        ``egress`` (POSTROUTING -o) or ``ingress`` (PREROUTING -i).
    queue : int
        NFQUEUE number.
    chain : str
        Our mangle chain's name.

    Returns
    -------
    install, remove : list of list of str
        Argument vectors, in order (remove: the jump rule first).
    """
    hook, flag = ("POSTROUTING", "-o") if direction == "egress" else ("PREROUTING", "-i")
    ipt = ["iptables", "-w", "5", "-t", "mangle"]
    install = [
        [*ipt, "-N", chain],
        [*ipt, "-A", chain, "-m", "mark", "--mark", f"{DUP_MARK:#x}", "-j", "RETURN"],
        [*ipt, "-A", chain, "-j", "NFQUEUE", "--queue-num", str(queue)],
        [*ipt, "-I", hook, "1", flag, dev, "-j", chain],
    ]
    remove = [
        [*ipt, "-D", hook, flag, dev, "-j", chain],
        [*ipt, "-F", chain],
        [*ipt, "-X", chain],
    ]
    return install, remove


def _prefix(netns: str | None) -> list[str]:
    return ["ip", "netns", "exec", netns] if netns else []


def _run(netns: str | None, cmd: list[str], check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run([*_prefix(netns), *cmd], capture_output=True, text=True, timeout=20)
    if check and r.returncode != 0:
        raise InjectorError(f"{'[' + netns + '] ' if netns else ''}{shlex.join(cmd)}: {r.stderr.strip()}")
    return r


def netem_available(netns: str | None, dev: str) -> tuple[bool, str]:
    """Whether ``tc`` accepts a netem qdisc on the device ``dev`` in the network namespace ``netns`` (None: the
    current one); tries one and removes it. Returns ``(ok, why)``, ``why`` tc's message when not ("" when ok)."""
    r = _run(netns, ["tc", "qdisc", "add", "dev", dev, "root", "netem", "delay", "0ms"], check=False)
    if r.returncode == 0:
        _run(netns, ["tc", "qdisc", "del", "dev", dev, "root"], check=False)
        return True, ""
    return False, r.stderr.strip()


# ---------------------------------------------------------------- the injector
