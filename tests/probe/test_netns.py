"""The netns lab helper: unique names, working links, attacker host, per-thread entry, cleanup."""

from __future__ import annotations

import socket
import subprocess
import threading

import pytest

from probe.netns import NetnsError, NetnsLab, entered


def namespaces() -> set[str]:
    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    return {line.split()[0] for line in out.splitlines() if line.strip()}


def test_names_are_unique_and_short_enough():
    labs = [NetnsLab() for _ in range(50)]
    assert len({lab.suffix for lab in labs}) == 50
    assert all(len(f"veth-{r}{p}") <= 15 for r in "abc" for p in "abc")


@pytest.mark.root
def test_two_hosts_linked_and_cleaned_up(require):
    require("ip", "ping")
    with NetnsLab() as lab:
        made = set(lab.namespaces)
        assert made <= namespaces() and len(made) == 2
        assert lab.a.addr.startswith("10.") and lab.a.addr.rsplit(".", 1)[0] == lab.b.addr.rsplit(".", 1)[0]
        assert lab.a.run(["ping", "-c", "1", "-W", "1", lab.b.addr]).returncode == 0
        # private to the lab: the root namespace has neither the address nor the device
        root = subprocess.run(["ip", "-o", "addr"], capture_output=True, text=True).stdout
        assert lab.a.addr not in root and lab.b.addr not in root
    assert not (made & namespaces())


@pytest.mark.root
def test_attacker_reaches_b_but_not_a(require):
    require("ip", "ping")
    with NetnsLab(attacker=True) as lab:
        assert lab.c.run(["ping", "-c", "1", "-W", "1", lab.b.addr_to("c")]).returncode == 0
        assert lab.c.run(["ping", "-c", "1", "-W", "1", lab.a.addr], check=False).returncode != 0
        assert lab.b.dev_to("c") != lab.b.dev
        assert lab.a.run(["ping", "-c", "1", "-W", "1", lab.b.addr]).returncode == 0


@pytest.mark.root
def test_cleanup_after_failure_in_body(require):
    require("ip")
    lab = NetnsLab()
    with pytest.raises(RuntimeError, match="boom"):
        with lab:
            made = set(lab.namespaces)
            raise RuntimeError("boom")
    assert not (made & namespaces())


@pytest.mark.root
def test_entered_moves_only_the_calling_thread(require):
    require("ip")
    with NetnsLab() as lab:
        with lab.b.entered():
            srv = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            srv.bind((lab.b.addr, 0))  # the address exists only inside b
            seen_inside = []
            t = threading.Thread(target=lambda: seen_inside.append(_can_bind(lab.b.addr)))
            t.start()
            t.join()
        assert seen_inside == [True]  # Linux: a thread started inside inherits the namespace
        assert not _can_bind(lab.b.addr)  # and we are back home
        with lab.a.entered():
            cli = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        cli.sendto(b"hi", srv.getsockname())  # sockets keep their namespace after the switch back
        srv.settimeout(2)
        assert srv.recvfrom(10)[0] == b"hi"
        srv.close()
        cli.close()
    with pytest.raises(FileNotFoundError):
        with entered("wt-does-not-exist"):
            pass


def _can_bind(addr: str) -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind((addr, 0))
        return True
    except OSError:
        return False
    finally:
        s.close()


@pytest.mark.root
def test_run_reports_failures(require):
    require("ip")
    with NetnsLab() as lab:
        with pytest.raises(NetnsError, match="exit"):
            lab.a.run(["false"])
        assert lab.a.run(["false"], check=False).returncode == 1
        p = lab.a.popen(["ip", "-o", "link"], stdout=subprocess.PIPE, text=True)
        assert lab.a.dev in p.communicate(timeout=10)[0]
