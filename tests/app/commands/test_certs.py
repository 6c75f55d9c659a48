"""`teleop certs`: v3 certificates with subjectAltName that the daemons really use for mutual TLS."""

from __future__ import annotations

import json
import secrets
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from common.io.mcaplog import read_log

ROOT = Path(__file__).resolve().parents[3]
TELEOP = str(Path(sys.executable).parent / "teleop")


def _text(crt: Path) -> str:
    return subprocess.run(["openssl", "x509", "-in", str(crt), "-noout", "-text"], capture_output=True, text=True,
                          check=True).stdout


def test_certs_are_v3_with_san_and_both_key_usages(tmp_path, require, capsys):
    require("openssl")
    out = tmp_path / "tls"
    assert main(["certs", "--out", str(out), "--host", "slave=10.0.0.2,slave.lab", "--host", "master=10.0.0.1"]) == 0
    printed = capsys.readouterr().out
    assert "mtls = true" in printed and f'tls_ca = "{out.resolve() / "ca.crt"}"' in printed
    t = _text(out / "slave.crt")
    assert "Version: 3" in t and "IP Address:10.0.0.2" in t and "DNS:slave.lab" in t
    assert "TLS Web Server Authentication" in t and "TLS Web Client Authentication" in t
    assert "CA:TRUE" in _text(out / "ca.crt")
    for n in ("slave", "master"):
        r = subprocess.run(["openssl", "verify", "-CAfile", str(out / "ca.crt"), str(out / f"{n}.crt")],
                           capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        assert (out / f"{n}.key").stat().st_mode & 0o077 == 0
    # a second call adds a host with the same CA; an existing host needs --force
    ca = (out / "ca.crt").read_bytes()
    assert main(["certs", "--out", str(out), "--host", "spare=10.0.0.3"]) == 0
    assert (out / "ca.crt").read_bytes() == ca
    assert main(["certs", "--out", str(out), "--host", "slave=10.0.0.2"]) == 2
    assert "--force" in capsys.readouterr().err
    assert main(["certs", "--out", str(out), "--host", "nope"]) == 2


def test_certs_with_a_relative_directory(tmp_path, require, monkeypatch):
    """`teleop certs --out tls ...` as the README writes it (openssl runs elsewhere: paths must resolve)."""
    require("openssl")
    monkeypatch.chdir(tmp_path)
    assert main(["certs", "--out", "tls", "--host", "slave=10.0.0.2"]) == 0
    assert (tmp_path / "tls" / "slave.crt").is_file() and (tmp_path / "tls" / "ca.key").is_file()


@pytest.mark.slow
def test_daemons_link_up_over_mutual_tls_with_these_certs(tmp_path, require):
    """The README's TLS recipe, run: certificates from `teleop certs`, the slave listening on tls/, the master
    connecting with mtls = true; both hold each other's packets. A master with a certificate from another
    CA does not."""
    require("openssl")
    assert main(["certs", "--out", str(tmp_path / "tls"), "--host", "slave=127.0.0.1", "--host",
                 "master=127.0.0.1"]) == 0
    assert main(["certs", "--out", str(tmp_path / "rogue"), "--host", "master=127.0.0.1"]) == 0
    port = 20000 + secrets.randbelow(20000)
    key = tmp_path / "key.hex"
    key.write_text(secrets.token_hex(32))
    key.chmod(0o600)

    def toml(role, d):
        p = tmp_path / f"{role}-{d}.toml"
        p.write_text(f'[transport]\ntls_cert = "{tmp_path / d / role}.crt"\ntls_key = "{tmp_path / d / role}.key"\n'
                     f'tls_ca = "{tmp_path / d}/ca.crt"\nmtls = true\n')
        return str(p)

    def pair(master_dir):
        slog, mlog = tmp_path / f"s-{master_dir}.mcap", tmp_path / f"m-{master_dir}.mcap"
        s = subprocess.Popen([TELEOP, "slave", "--config", toml("slave", "tls"), "--listen", f"tls/127.0.0.1:{port}",
                              "--key-file", str(key), "--echo-bind", "", "--duration", "4s", "--log", str(slog)],
                             stderr=subprocess.PIPE, text=True, cwd=ROOT)
        m = subprocess.Popen([TELEOP, "master", "--config", toml("master", master_dir), "--connect",
                              f"tls/127.0.0.1:{port}", "--key-file", str(key), "--table", "default",
                              "--listen", "tcp/127.0.0.1:0", "--probe",
                              "inband", "--duration", "3s", "--log", str(mlog)],
                             stderr=subprocess.PIPE, text=True, cwd=ROOT)
        errs = [p.communicate(timeout=60)[1] for p in (m, s)]
        return m.returncode, s.returncode, read_log(mlog), read_log(slog), errs

    rc_m, rc_s, ml, sl, errs = pair("tls")
    assert rc_s == 0 and rc_m == 0, errs
    assert ml["/master/state"]["has_peer"].sum() > 500, errs
    assert sl["/slave/state"]["has_peer"].sum() > 500, errs
    rc_m, rc_s, ml, sl, errs = pair("rogue")
    assert np.sum(ml["/master/state"]["has_peer"]) == 0 and np.sum(sl["/slave/state"]["has_peer"]) == 0
    assert json.dumps(errs)  # both ran to their duration without a traceback
    assert "Traceback" not in errs[0] + errs[1]
