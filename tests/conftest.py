"""Shared test fixtures.

Tests marked ``@pytest.mark.root`` need root (network namespaces, raw sockets, iptables).
Off-root they skip with a reason; under CI (``CI`` set) a skip would hide a regression, so
they fail instead.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

IN_CI = os.environ.get("CI", "").lower() not in ("", "0", "false", "no")
APT_LIST = Path(__file__).resolve().parent.parent / "deploy" / "apt-packages.txt"


def apt_packages() -> dict[str, list[str]]:
    """deploy/apt-packages.txt as {package: [commands it provides]} (the one list of system packages)."""
    out: dict[str, list[str]] = {}
    for line in APT_LIST.read_text().splitlines():
        words = line.split("#", 1)[0].split()
        if words:
            out[words[0]] = words[1:]
    return out


def package_of(tool: str) -> str | None:
    return next((p for p, tools in apt_packages().items() if tool in tools), None)


def _root_problem() -> str | None:
    if os.geteuid() != 0:
        return "needs root for network namespaces"
    if shutil.which("ip") is None:
        return "needs iproute2 (`ip`)"
    return None


def pytest_runtest_setup(item: pytest.Item) -> None:
    if item.get_closest_marker("root") is None:
        return
    problem = _root_problem()
    if problem is None:
        return
    if IN_CI:
        pytest.fail(f"CI requires this root test to run, but it {problem}")
    pytest.skip(problem)


@pytest.fixture
def require(request):
    """``require("iptables")``: skip (fail under CI) when a system tool is missing."""

    def _need(*tools: str) -> None:
        missing = [t for t in tools if shutil.which(t) is None]
        if missing:
            pkgs = sorted({package_of(t) or f"<{t}: not in deploy/apt-packages.txt>" for t in missing})
            msg = f"needs system tools: {', '.join(missing)} (apt-get install -y {' '.join(pkgs)})"
            if IN_CI:
                pytest.fail(msg)
            pytest.skip(msg)

    return _need


@pytest.fixture
def lab(require):
    """Two throw-away network namespaces ``lab.a``, ``lab.b`` joined by a veth pair (probe.netns.NetnsLab),
    deleted afterwards with everything in them. Root tests only."""
    require("ip", "iptables", "ping")
    from probe.netns import NetnsLab

    with NetnsLab() as lab:
        yield lab


@pytest.fixture
def mangle_rules():
    """``mangle_rules(host)``: the iptables mangle table of a lab host (where the NFQUEUE rules go)."""
    return lambda host: host.run(["iptables", "-t", "mangle", "-S"]).stdout


@pytest.fixture
def free_port():
    """``free_port(kind=SOCK_DGRAM)``: a port on 127.0.0.1 nothing listens on right now."""
    import socket

    def pick(kind: int = socket.SOCK_DGRAM) -> int:
        with socket.socket(socket.AF_INET, kind) as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]

    return pick


@pytest.fixture
def rtt_csv():
    """``rtt_csv(path, rtt_ms, interval=1.0)``: write a canonical RTT trace (``t_s,rtt_ms``), return the path."""

    def write(path: Path, rtt_ms: list[float], interval: float = 1.0) -> Path:
        lines = ["t_s,rtt_ms"] + [f"{i * interval:.3f},{r:.3f}" for i, r in enumerate(rtt_ms)]
        path.write_text("\n".join(lines) + "\n")
        return path

    return write
