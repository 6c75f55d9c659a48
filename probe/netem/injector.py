"""Delay injector for one direction of one interface: ``tc netem`` where the kernel has it, else NFQUEUE.

``with Injector(ns, dev, NetemSpec(delay_ms=50, jitter_ms=10, loss=0.01)) as inj: ...; inj.set(spec)``

Backends:

* ``netem``: ``tc qdisc ... netem`` on the device (egress) or on an IFB device fed by an ingress
  mirred redirect (ingress). Command building is pure (:func:`tc_commands`) and unit-tested.
* ``nfqueue``: an iptables ``mangle`` rule sends every IPv4 packet of the device and direction
  (``POSTROUTING -o dev`` for egress, ``PREROUTING -i dev`` for ingress) to an NFQUEUE; a worker
  subprocess inside the namespace (``netfilterqueue``) holds each packet for its drawn delay and
  then accepts it, drops it (loss) or also re-sends a copy through a raw socket (duplicate, the
  copy is marked so it skips the queue). By default packets are not accepted late but dropped
  at once and their bytes re-sent through the (marked) raw socket at the due time:
  - ingress: the kernel timestamps a received packet at the device, before PREROUTING, so an
    accepted-late packet would look on time to every receiver that reads kernel timestamps
    (iputils ping, our probers). Re-sent ingress packets arrive via ``lo`` (addresses unchanged).
  - egress: a packet held inside the sender's stack still counts against TCP Small Queues, which
    throttles a TCP sender to a few packets per RTT (measured: 1.1 MB/s at 10 ms RTT, the same
    trap as netem on the sending host); re-sent, the original is freed at once, as on a real path.
  ``Injector(..., reinject=False)`` accepts egress packets late instead. The worker runs at the
  lowest real-time priority (SCHED_FIFO 1) when allowed. Packets are released FIFO by default (a packet
  is never released before the one queued ahead of it, as on a real path); ``reorder=True`` releases
  in due-time order, so i.i.d. jitter reorders them as bare netem does. The worker is driven over a
  JSON-lines control pipe: ``set`` changes the delay law while running, ``stats`` reads the counters.

Delay law (:class:`probe.netem.spec.NetemDelay`, pure): constant ``delay_ms`` plus jitter of standard deviation
``jitter_ms`` truncated at 0 -- by default the simulator's correlated process
(``common.science.channel.SmoothJitter``, time constant ``jitter_tau_ms``), FIFO; ``reorder=True`` draws it
i.i.d. per packet (netem's own law); or trace replay -- the one-way delay is RTT/2 of the trace
interpolated at the elapsed wall time since the spec was set (looping; a lost sample drops the
packets of its interval), plus the jitter if given. Bernoulli loss and duplication on top. Real netem
gets a ``pfifo`` child qdisc when FIFO is asked for, which stops its jitter from reordering.

Removal is clean: the jump rule goes first (no new packets queued), then the worker drains the
queue, accepts everything it still holds, unbinds and exits, then the chain is deleted.
:func:`clear` removes leftovers of a crashed run. :class:`Partition` cuts a device both ways.
"""

from __future__ import annotations

import atexit
import json
import secrets
import select
import subprocess
import sys
import threading

from probe.netem.commands import (
    CHAIN_PREFIX,
    DIRECTIONS,
    PART_PREFIX,
    _prefix,
    _run,
    ifb_name,
    netem_available,
    nfqueue_rules,
    tc_commands,
)
from probe.netem.spec import InjectorError, NetemSpec

_LIVE: set = set()  # strong refs: an unreferenced injector must still be stopped at exit


@atexit.register
def _stop_live() -> None:
    # A forgotten injector would leave its rule behind, and a queue nobody reads drops everything.
    for inj in list(_LIVE):
        try:
            inj.stop()
        except Exception:
            pass


class Injector:
    """Impair one direction of a device (module docstring).

    Use as a context manager or call start()/stop(). ``set(spec)`` retunes it while running.

    Parameters
    ----------
    netns : str or None
        Network namespace (None: the current one).
    dev : str
        The device.
    spec : NetemSpec
        The impairment.
    direction : str
        ``egress`` or ``ingress``.
    backend : str
        'auto' (netem if the kernel accepts it, else nfqueue), 'netem' or 'nfqueue'.
    seed : int, optional
        Random seed of the worker's delay law.
    reinject : bool
        nfqueue: re-send held egress packets through a raw socket (default) rather than accept them late
        (ingress always re-sends).

    Raises
    ------
    ValueError
        A bad direction or backend.
    """

    def __init__(self, netns: str | None, dev: str, spec: NetemSpec, direction: str = "egress",
                 backend: str = "auto", seed: int | None = None, reinject: bool = True):
        if direction not in DIRECTIONS:
            raise ValueError(f"direction must be egress or ingress, not {direction!r}")
        if backend not in ("auto", "netem", "nfqueue"):
            raise ValueError(f"backend must be auto, netem or nfqueue, not {backend!r}")
        self.netns, self.dev, self.spec, self.direction = netns, dev, spec, direction
        self.requested_backend = backend
        self.backend: str | None = None
        self.seed = seed
        # nfqueue: re-send held packets through a raw socket (True) or accept them late (False, egress
        # only; ingress always re-sends). See the module docstring for why re-sending is the default.
        self.reinject = reinject or direction == "ingress"
        self._proc: subprocess.Popen | None = None
        self._remove: list[list[str]] = []
        self._lock = threading.Lock()
        self.final_stats: dict | None = None
        self.worker_pid: int | None = None  # nfqueue backend: the worker's pid (inside the namespace)
        self.sched: str | None = None  # worker's scheduling class: "fifo" (real-time) or "other"
        self.t0_ns: int | None = None  # monotonic time the current spec (and its trace clock) started
        self.queue: int | None = None
        self.chain: str | None = None

    # -- lifecycle
    def start(self) -> Injector:
        """Install the impairment (the backend chosen now).

        Returns
        -------
        Injector
            Itself.

        Raises
        ------
        InjectorError
            Already started, or a command or the worker failed (what was installed is removed).
        """
        if self.backend is not None:
            raise InjectorError("injector already started")
        want = self.requested_backend
        if want == "auto":
            ok, _why = (False, "trace") if self.spec.trace else netem_available(self.netns, self.dev)
            want = "netem" if ok else "nfqueue"
        if want == "netem":
            self._start_netem()
        else:
            self._start_nfqueue()
        self.backend = want
        _LIVE.add(self)
        return self

    def _start_netem(self) -> None:
        done = []
        try:
            for cmd in tc_commands(self.dev, self.direction, self.spec, "add"):
                _run(self.netns, cmd)
                done.append(cmd)
        except InjectorError:
            for cmd in tc_commands(self.dev, self.direction, self.spec, "del"):
                _run(self.netns, cmd, check=False)
            raise
        self._remove = tc_commands(self.dev, self.direction, self.spec, "del")

    def _start_nfqueue(self) -> None:
        try:
            import netfilterqueue  # noqa: F401  (fail here, clearly, not in the worker)
        except ImportError:
            raise InjectorError("the nfqueue backend needs the netfilterqueue package "
                                "(pip install '.[netem]'; Debian libnetfilter-queue-dev)") from None
        last = ""
        for _attempt in range(3):
            queue = 1000 + secrets.randbelow(60000)
            chain = f"{CHAIN_PREFIX}{queue}{self.direction[0].upper()}"
            cmd = [*_prefix(self.netns), sys.executable, "-c",
                   "from probe.netem.worker import worker_main; worker_main()",
                   str(queue), json.dumps(self.spec.to_json()),
                   str(self.seed if self.seed is not None else -1),
                   "1" if self.reinject else "0"]
            proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True, bufsize=1)
            hello = self._readline(proc, 10.0)
            if hello.get("ready"):
                self._proc = proc
                self.worker_pid = int(hello["pid"])
                self.t0_ns = int(hello["t0_ns"])
                self.sched = hello.get("sched")
                self.queue, self.chain = queue, chain
                break
            proc.kill()
            _out, err = proc.communicate(timeout=5)
            last = hello.get("error") or err.strip() or "worker exited"
        else:
            raise InjectorError(f"NFQUEUE worker failed to start: {last}")
        install, remove = nfqueue_rules(self.dev, self.direction, queue, chain)
        self._remove = remove
        try:
            for cmd in install:
                _run(self.netns, cmd)
        except InjectorError:
            self._teardown()
            raise

    @staticmethod
    def _readline(proc: subprocess.Popen, timeout: float) -> dict:
        assert proc.stdout is not None
        r, _, _ = select.select([proc.stdout], [], [], timeout)
        if not r:
            return {"error": "timeout waiting for the worker"}
        line = proc.stdout.readline()
        if not line:
            return {"error": "worker closed its pipe"}
        try:
            return json.loads(line)
        except ValueError:
            return {"error": f"bad worker reply {line!r}"}

    def _call(self, msg: dict, timeout: float = 10.0) -> dict:
        with self._lock:
            if self._proc is None or self._proc.poll() is not None:
                raise InjectorError("NFQUEUE worker is not running")
            assert self._proc.stdin is not None
            self._proc.stdin.write(json.dumps(msg) + "\n")
            self._proc.stdin.flush()
            rep = self._readline(self._proc, timeout)
        if "error" in rep:
            raise InjectorError(rep["error"])
        return rep

    def set(self, spec: NetemSpec) -> None:
        """Change the impairment while running (takes effect for packets arriving from now on).

        Parameters
        ----------
        spec : NetemSpec
            The new impairment.

        Raises
        ------
        InjectorError
            Not started, or the change failed.
        """
        if self.backend == "netem":
            for cmd in tc_commands(self.dev, self.direction, spec, "change"):
                _run(self.netns, cmd)
        elif self.backend == "nfqueue":
            self.t0_ns = int(self._call({"op": "set", "spec": spec.to_json()})["t0_ns"])
        else:
            raise InjectorError("injector not started")
        self.spec = spec

    def stats(self) -> dict:
        """The counters.

        Returns
        -------
        dict
            nfqueue: seen, passed, delayed, dropped, duplicated, held, max_held, dup_errors, reinject_errors,
            the spec, the release lateness percentiles (``lateness_us``, us) and the wake-up compensation
            (``wake_comp_us``); netem: tc's statistics; stopped: the final counters.
        """
        if self.backend == "nfqueue":
            return self._call({"op": "stats"})
        if self.backend == "netem":
            dev = self.dev if self.direction == "egress" else ifb_name(self.dev)
            r = _run(self.netns, ["tc", "-s", "qdisc", "show", "dev", dev], check=False)
            return {"backend": "netem", "tc": r.stdout}
        return dict(self.final_stats or {})

    def _teardown(self) -> dict:
        final: dict = {}
        first = self._remove[:1] if self.backend == "nfqueue" or self._proc else []
        for cmd in first:  # stop queueing new packets before the worker lets go
            _run(self.netns, cmd, check=False)
        if self._proc is not None:
            try:
                if self._proc.poll() is None:
                    final = self._call({"op": "stop"}, timeout=15.0)
            except (InjectorError, OSError, ValueError):
                pass
            try:
                self._proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(timeout=5)
            for f in (self._proc.stdin, self._proc.stdout, self._proc.stderr):
                if f:
                    f.close()
            self._proc = None
        for cmd in self._remove[len(first):]:
            _run(self.netns, cmd, check=False)
        self._remove = []
        return final

    def stop(self) -> dict:
        """Remove the impairment (the jump rule first, then the worker drains, then the chain).

        Returns
        -------
        dict
            The final counters (nfqueue).
        """
        if self.backend is None and self._proc is None:
            return dict(self.final_stats or {})
        self.final_stats = self._teardown()
        self.backend = None
        _LIVE.discard(self)
        return self.final_stats

    def __enter__(self) -> Injector:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def clear(netns: str | None, dev: str | None = None) -> list[str]:
    """Remove every injector/partition chain (ours by name prefix) and netem qdisc left on a device.

    Parameters
    ----------
    netns : str or None
        Network namespace (None: the current one).
    dev : str, optional
        The device (None: all devices' chains; no qdiscs).

    Returns
    -------
    list of str
        What was removed (``mangle/WTQ...``, ``netem on DEV``, ...).
    """
    removed = []
    for table, prefix in (("mangle", CHAIN_PREFIX), ("filter", PART_PREFIX)):
        ipt = ["iptables", "-w", "5", "-t", table]
        r = _run(netns, [*ipt, "-S"], check=False)
        chains = set()
        for line in r.stdout.splitlines():
            parts = line.split()
            if len(parts) >= 2 and parts[0] == "-A" and "-j" in parts:
                target = parts[parts.index("-j") + 1]
                if target.startswith(prefix) and not parts[1].startswith(prefix):
                    if dev is None or dev in parts:
                        _run(netns, [*ipt, "-D", *parts[1:]], check=False)
                        chains.add(target)
            if dev is None and len(parts) == 2 and parts[0] == "-N" and parts[1].startswith(prefix):
                chains.add(parts[1])
        for ch in sorted(chains):
            _run(netns, [*ipt, "-F", ch], check=False)
            if _run(netns, [*ipt, "-X", ch], check=False).returncode == 0:
                removed.append(f"{table}/{ch}")
    if dev:
        for d in (dev, ifb_name(dev)):
            r = _run(netns, ["tc", "qdisc", "show", "dev", d], check=False)
            if "netem" in r.stdout:
                _run(netns, ["tc", "qdisc", "del", "dev", d, "root"], check=False)
                removed.append(f"netem on {d}")
        r = _run(netns, ["tc", "qdisc", "show", "dev", dev, "ingress"], check=False)
        if "ffff:" in r.stdout:
            _run(netns, ["tc", "qdisc", "del", "dev", dev, "ingress"], check=False)
            _run(netns, ["ip", "link", "del", ifb_name(dev)], check=False)
            removed.append(f"ingress redirect on {dev}")
    return removed


class Partition:
    """Drop all IPv4 traffic in and out of a device (iptables filter DROP both ways) until removed.
    ``with Partition(ns, dev): ...`` or ``p = Partition(ns, dev).apply(); ...; p.remove()``; ``netns`` (None:
    the current one) and ``dev`` as for :class:`Injector`.
    """

    def __init__(self, netns: str | None, dev: str):
        self.netns, self.dev = netns, dev
        self.chain = f"{PART_PREFIX}{secrets.token_hex(3)}"
        ipt = ["iptables", "-w", "5"]
        self._install = [
            [*ipt, "-N", self.chain],
            [*ipt, "-A", self.chain, "-j", "DROP"],
            [*ipt, "-I", "INPUT", "1", "-i", dev, "-j", self.chain],
            [*ipt, "-I", "OUTPUT", "1", "-o", dev, "-j", self.chain],
            [*ipt, "-I", "FORWARD", "1", "-i", dev, "-j", self.chain],
            [*ipt, "-I", "FORWARD", "1", "-o", dev, "-j", self.chain],
        ]
        self._remove = [
            [*ipt, "-D", "INPUT", "-i", dev, "-j", self.chain],
            [*ipt, "-D", "OUTPUT", "-o", dev, "-j", self.chain],
            [*ipt, "-D", "FORWARD", "-i", dev, "-j", self.chain],
            [*ipt, "-D", "FORWARD", "-o", dev, "-j", self.chain],
            [*ipt, "-F", self.chain],
            [*ipt, "-X", self.chain],
        ]
        self.active = False

    def apply(self) -> Partition:
        """Cut the device.

        Returns
        -------
        Partition
            Itself.

        Raises
        ------
        InjectorError
            A rule could not be installed (what was installed is removed).
        """
        try:
            for cmd in self._install:
                _run(self.netns, cmd)
        except InjectorError:
            self.remove()
            raise
        self.active = True
        return self

    def remove(self) -> None:
        """Heal the device (harmless when not applied)."""
        for cmd in self._remove:
            _run(self.netns, cmd, check=False)
        self.active = False

    def __enter__(self) -> Partition:
        return self.apply()

    def __exit__(self, *exc) -> None:
        self.remove()


# ---------------------------------------------------------------- the NFQUEUE worker (subprocess)




