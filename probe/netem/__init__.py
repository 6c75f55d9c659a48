"""Delay injection for one direction of one interface: ``tc netem`` where the kernel has it, else NFQUEUE.

Four modules, bottom-up: :mod:`~probe.netem.spec` (the impairment and its delay law, pure),
:mod:`~probe.netem.commands` (tc/iptables command builders, pure), :mod:`~probe.netem.worker` (the
NFQUEUE worker subprocess) and :mod:`~probe.netem.injector` (installs, drives and removes either
backend; :class:`Partition`). The public names are importable from ``probe.netem``.
"""

from probe.netem.commands import DIRECTIONS, netem_args, netem_available, nfqueue_rules, tc_commands
from probe.netem.injector import Injector, Partition, clear
from probe.netem.spec import InjectorError, NetemDelay, NetemSpec, parse_fraction, parse_ms

__all__ = ["DIRECTIONS", "Injector", "InjectorError", "NetemDelay", "NetemSpec", "Partition", "clear",
           "netem_args", "netem_available", "nfqueue_rules", "parse_fraction", "parse_ms", "tc_commands"]
