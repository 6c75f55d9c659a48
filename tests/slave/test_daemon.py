"""slave.daemon: the slave's config defaults, its core and link, and what runs beside its loop: the
embedded echo responder answering probes, and one that cannot bind refused in one line before any log
exists."""

from __future__ import annotations

import socket

import pytest

from common.errors import UserError
from common.io.runconfig import LinkConfig, session_id
from slave.daemon import EchoConfig, SlaveConfig, SlaveRole, SlaveSide


def test_config_defaults():
    c = SlaveConfig()
    # the echo: on the listen address ("auto"), keyed with the link key, in a process of its own (issue 8)
    assert c.session == "default" and c.echo == EchoConfig() and c.echo.bind == "auto" and c.echo.key_file is None
    # the slave (robot host) listens; the master connects to it
    assert c.transport.listen == ("udp/127.0.0.1:7447",) and not c.transport.connect
    assert c.control.rate_hz == 1000.0 and c.control.timeout_ms == 100.0 and not c.link.insecure


def test_role_builds_the_slaves_core_on_the_sessions_link():
    role = SlaveRole()
    core = role.build_core(SlaveConfig(session="lab1"), None)
    assert role.name == "slave" and role.table(SlaveConfig()) is None
    assert core.link.role == "slave" and core.link.session_id == session_id("lab1") and core.port.safe


def test_the_echo_responder_answers_beside_the_loop():
    from probe.udpecho import UdpEchoProber

    side = SlaveSide(SlaveConfig(echo=EchoConfig(bind="127.0.0.1:0"), link=LinkConfig(insecure=True)))
    try:
        side.start()
        assert side.before_tick(0) == [] and SlaveSide.topics == ()
        with UdpEchoProber("127.0.0.1", side.echo.address[1], 1.0) as pr:
            got = pr.run(10, 200)
    finally:
        side.close()
    assert sum(not s.lost for s in got) == 10
    echo = side.summary()["echo"]
    assert echo["answered"] == 10 and echo["dropped"] == {} and echo["process"] and not echo["keyed"]
    assert SlaveSide(SlaveConfig(echo=EchoConfig(bind=""))).summary() == {}  # echo off


def test_an_echo_that_cannot_bind_is_one_line_before_any_log(tmp_path, capsys):
    from app.cli import main

    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind(("127.0.0.1", 0))
    bind = f"127.0.0.1:{taken.getsockname()[1]}"
    try:
        with pytest.raises(UserError, match=f"echo: cannot bind UDP {bind}"):
            SlaveSide(SlaveConfig(echo=EchoConfig(bind=bind), link=LinkConfig(insecure=True)))
        log = tmp_path / "s.mcap"
        assert main(["slave", "--insecure", "--echo-bind", bind, "--duration", "1", "--log", str(log)]) == 2
    finally:
        taken.close()
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"echo: cannot bind UDP {bind}" in err and not log.exists()
