"""Throw-away hosts in Linux network namespaces, for tests and for trying things on one machine.

``with NetnsLab() as lab:`` creates two namespaces ``a`` and ``b`` joined by a veth pair on a
random private /24 (``10.R.S.0/24``; a = .1, b = .2); ``NetnsLab(attacker=True)`` adds a third
host ``c`` joined to ``b`` by its own veth pair on a second random /24, so an attacker can reach
the slave side without sharing (or being delayed by) the a-b link. ``NetnsLab(router=True)`` instead
makes a star around a third host ``r`` (issue 16: sites that cannot reach each other): ``a`` and ``b``
each linked only to ``r`` on their own /24, IP forwarding off in ``r`` (a new namespace's default), so
``a`` and ``b`` have **no route** to each other and meet only through a Zenoh router run in ``r``; there
``attacker=True`` links ``c`` to ``r`` (an outsider on the router's network). Every name carries a random
suffix, so several labs (other engineers' tests included) coexist on one machine. Teardown deletes
the namespaces, which removes their veths, addresses, qdiscs and iptables rules with them; it runs
even when setup failed half-way.

Two ways to act inside a namespace:

* ``host.run(cmd)`` / ``host.popen(cmd)``: a subprocess under ``ip netns exec``;
* ``with host.entered(): sock = socket.socket(...)``: the *calling thread* switches namespace
  (``setns(2)``), so sockets created there live in the namespace while the rest of the process
  stays put; the thread switches back on exit (threads *started* inside the block begin in the
  namespace too). This is how in-process probers/servers are tested.

Needs root (CAP_SYS_ADMIN) and iproute2.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import random
import secrets
import subprocess
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

CLONE_NEWNET = 0x40000000
_libc = ctypes.CDLL(None, use_errno=True)


class NetnsError(RuntimeError):
    """A namespace command failed; the message has the command and its stderr."""


def _ip(*args: str, timeout: float = 10.0) -> None:
    cmd = ["ip", *args]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if r.returncode != 0:
        raise NetnsError(f"{' '.join(cmd)}: {r.stderr.strip() or r.returncode}")


def _setns(fd: int) -> None:
    if _libc.setns(fd, CLONE_NEWNET) != 0:
        e = ctypes.get_errno()
        raise NetnsError(f"setns: {os.strerror(e)}")


@contextlib.contextmanager
def entered(ns: str) -> Iterator[None]:
    """Run the body with the calling thread inside network namespace ``ns`` (then switch back).

    Sockets created in the body stay in ``ns`` for their whole life, wherever they are used later.
    """
    with open("/proc/thread-self/ns/net", "rb") as home, open(f"/run/netns/{ns}", "rb") as target:
        _setns(target.fileno())
        try:
            yield
        finally:
            _setns(home.fileno())


def exec_prefix(ns: str) -> list[str]:
    """The argv prefix that runs a command inside ``ns``."""
    return ["ip", "netns", "exec", ns]


def run_in(ns: str, cmd: Sequence[str], *, check: bool = True, timeout: float = 30.0,
           input: str | None = None) -> subprocess.CompletedProcess:
    """Run ``cmd`` inside ``ns``, capture its output as text; ``check`` raises NetnsError on failure."""
    r = subprocess.run([*exec_prefix(ns), *cmd], capture_output=True, text=True, timeout=timeout,
                       input=input)
    if check and r.returncode != 0:
        raise NetnsError(f"[{ns}] {' '.join(cmd)}: exit {r.returncode}: {r.stderr.strip()}")
    return r


@dataclass
class Host:
    """One namespace of a lab. ``addr`` is its address on the link to ``b`` (for ``b``: towards ``a``)."""

    name: str  # short role: "a", "b", "c"
    ns: str  # namespace name
    addr: str
    dev: str  # its interface on the main link
    links: dict[str, tuple[str, str]] = field(default_factory=dict)  # peer role -> (dev, own addr)

    def run(self, cmd: Sequence[str], **kw) -> subprocess.CompletedProcess:
        return run_in(self.ns, cmd, **kw)

    def popen(self, cmd: Sequence[str], **kw) -> subprocess.Popen:
        return subprocess.Popen([*exec_prefix(self.ns), *cmd], **kw)

    def entered(self) -> contextlib.AbstractContextManager[None]:
        return entered(self.ns)

    def addr_to(self, peer: str) -> str:
        """This host's address on its link to ``peer``."""
        return self.links[peer][1]

    def dev_to(self, peer: str) -> str:
        return self.links[peer][0]


def _random_subnets(n: int, rng: random.Random) -> list[str]:
    # 10.R.S.0/24 with R in 64..254 keeps clear of the 10.0.x.x ranges people tend to use by hand.
    seen: set[tuple[int, int]] = set()
    while len(seen) < n:
        seen.add((rng.randint(64, 254), rng.randint(0, 255)))
    return [f"10.{r}.{s}" for r, s in seen]


class NetnsLab:
    """Two (or three) hosts in fresh network namespaces; a context manager that always cleans up.

    Attributes after ``__enter__``: ``a``, ``b`` (``c`` with ``attacker=True``, ``r`` with ``router=True``) as
    :class:`Host`. ``a.addr``/``b.addr`` are the two ends of the main link (with ``router``: each one's address
    towards ``r``; ``r.addr_to("a")``/``r.addr_to("b")`` are the router's), ``a.dev``/``b.dev`` its interfaces.
    """

    def __init__(self, attacker: bool = False, prefix: str = "wt", mtu: int = 1500, router: bool = False):
        self.attacker = attacker
        self.router = router
        self.suffix = secrets.token_hex(3)
        self.prefix = prefix
        self.mtu = mtu
        self._created: list[str] = []
        self.hosts: dict[str, Host] = {}

    def ns_name(self, role: str) -> str:
        return f"{self.prefix}-{self.suffix}-{role}"

    def __getattr__(self, role: str) -> Host:
        hosts = self.__dict__.get("hosts", {})
        if role in hosts:
            return hosts[role]
        raise AttributeError(role)

    def _link(self, r1: str, r2: str, subnet: str) -> None:
        n1, n2 = self.ns_name(r1), self.ns_name(r2)
        d1, d2 = f"veth-{r1}{r2}", f"veth-{r2}{r1}"
        # Creating both ends directly inside their namespaces means the names never touch the root ns.
        _ip("link", "add", d1, "netns", n1, "mtu", str(self.mtu), "type", "veth", "peer", "name", d2,
            "netns", n2, "mtu", str(self.mtu))
        for ns, dev, host in ((n1, d1, 1), (n2, d2, 2)):
            _ip("-n", ns, "addr", "add", f"{subnet}.{host}/24", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
        self.hosts[r1].links[r2] = (d1, f"{subnet}.1")
        self.hosts[r2].links[r1] = (d2, f"{subnet}.2")

    def create(self) -> NetnsLab:
        roles = ["a", "b", "c"] if self.attacker else ["a", "b"]
        if self.router:
            roles.append("r")
        subnets = _random_subnets(3, random.Random(secrets.randbits(64)))
        try:
            for role in roles:
                ns = self.ns_name(role)
                _ip("netns", "add", ns)
                self._created.append(ns)
                _ip("-n", ns, "link", "set", "lo", "up")
                self.hosts[role] = Host(role, ns, "", "")
            hub = "r" if self.router else "b"
            if self.router:
                self._link("a", "r", subnets[0])
                self._link("b", "r", subnets[1])
            else:
                self._link("a", "b", subnets[0])
            if self.attacker:
                self._link("c", hub, subnets[2])
            a, b = self.hosts["a"], self.hosts["b"]
            a.dev, a.addr = a.links["r" if self.router else "b"]
            b.dev, b.addr = b.links["r" if self.router else "a"]
            if self.router:
                r = self.hosts["r"]
                r.dev, r.addr = r.links["a"]
                # the point of this topology: r must not forward between the sites (a fresh namespace
                # starts with forwarding off; say so explicitly rather than rely on it)
                _ip("netns", "exec", r.ns, "sysctl", "-q", "-w", "net.ipv4.ip_forward=0")
            if self.attacker:
                c = self.hosts["c"]
                c.dev, c.addr = c.links[hub]
        except BaseException:
            self.destroy()
            raise
        return self

    def destroy(self) -> None:
        """Delete every namespace this lab made (their interfaces and firewall rules go with them)."""
        errors = []
        for ns in reversed(self._created):
            try:
                _ip("netns", "del", ns)
            except (NetnsError, subprocess.TimeoutExpired) as e:
                errors.append(str(e))
        self._created.clear()
        if errors:
            raise NetnsError("; ".join(errors))

    def __enter__(self) -> NetnsLab:
        return self.create()

    def __exit__(self, *exc) -> None:
        self.destroy()

    @property
    def namespaces(self) -> list[str]:
        return list(self._created)
