"""``teleop certs``: a private CA and one TLS certificate per host, ready for mutual TLS between the daemons.

    teleop certs --out /etc/waveteleop/tls --host slave=10.0.0.2 --host master=10.0.0.1

writes ``ca.crt``/``ca.key`` (made once; later calls reuse them to add hosts) and ``NAME.crt``/``NAME.key`` per
``--host NAME=ADDR[,ADDR...]`` (IPs and DNS names; each becomes a subjectAltName), then prints the ``[transport]``
lines of each role's TOML. What Zenoh's TLS (rustls) needs, and what the openssl one-liners people reach for
do not give: X.509 **v3** certificates (``openssl x509 -req`` without an extension file makes v1, refused with
``UnsupportedCertVersion``), the peer's address in **subjectAltName** (the CN is not checked), and
``extendedKeyUsage = serverAuth, clientAuth`` because with ``mtls = true`` each daemon both serves and presents
a client certificate. Keys are EC P-256, mode 0600. It runs the ``openssl`` command (Debian package openssl).
Copy ``ca.crt`` and a host's own pair to that host only; ``ca.key`` stays on the machine that signs.
"""

from __future__ import annotations

import argparse
import ipaddress
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

from common.errors import UserError
from common.units import nonneg


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="directory for the CA and host files")
    p.add_argument("--host", action="append", required=True, metavar="NAME=ADDR[,ADDR]",
                   help="a host certificate: NAME (file name and CN) and the addresses/DNS names peers dial it by")
    p.add_argument("--days", type=nonneg(int, positive=True), default=825, help="validity (default 825 days)")
    p.add_argument("--ca-name", default="waveteleop-ca", help="the CA's common name (default waveteleop-ca)")
    p.add_argument("--force", action="store_true", help="overwrite existing host files")


def parse_host(spec: str) -> tuple[str, list[str]]:
    name, sep, addrs = spec.partition("=")
    name = name.strip()
    if not sep or not name or not all(c.isalnum() or c in "-_." for c in name):
        raise UserError(f"--host {spec!r}: expected NAME=ADDR[,ADDR...], e.g. slave=10.0.0.2")
    items = [a.strip() for a in addrs.split(",") if a.strip()]
    if not items:
        raise UserError(f"--host {spec!r}: give at least one address or DNS name")
    return name, items


def san(items: list[str]) -> str:
    out = []
    for a in items:
        try:
            out.append(f"IP:{ipaddress.ip_address(a)}")
        except ValueError:
            if not all(c.isalnum() or c in "-." for c in a):
                raise UserError(f"{a!r} is neither an IP address nor a DNS name") from None
            out.append(f"DNS:{a}")
    return ",".join(out)


def _openssl(*args: str, cwd: Path) -> None:
    r = subprocess.run(["openssl", *args], cwd=cwd, capture_output=True, text=True, timeout=60)
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or ["failed"])[-1]
        raise UserError(f"openssl {args[0]}: {last}")


def make_certs(out: Path, hosts: list[tuple[str, list[str]]], days: int = 825, ca_name: str = "waveteleop-ca",
               force: bool = False) -> dict[str, Path]:
    """Create (or reuse) the CA in ``out`` and sign one certificate per host; returns name -> path."""
    if shutil.which("openssl") is None:
        raise UserError("teleop certs needs the openssl command (Debian: apt-get install openssl)")
    out = Path(out).resolve()  # openssl runs in a temporary directory: relative paths would land there
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"--out {out}: {e.strerror}") from None
    made: dict[str, Path] = {"ca.crt": out / "ca.crt", "ca.key": out / "ca.key"}
    old = os.umask(0o077)
    try:
        with tempfile.TemporaryDirectory() as td:
            tmp = Path(td)
            if not (out / "ca.key").exists() or not (out / "ca.crt").exists():
                (tmp / "ca.ext").write_text("basicConstraints=critical,CA:TRUE,pathlen:0\n"
                                            "keyUsage=critical,keyCertSign,cRLSign\n"
                                            "subjectKeyIdentifier=hash\n")
                _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
                         "-keyout", str(out / "ca.key"), "-out", str(out / "ca.crt"), "-days", str(days),
                         "-subj", f"/CN={ca_name}", "-extensions", "v3_ca", "-config", _req_config(tmp), cwd=tmp)
            for name, addrs in hosts:
                crt, key = out / f"{name}.crt", out / f"{name}.key"
                if (crt.exists() or key.exists()) and not force:
                    raise UserError(f"{crt} exists (use --force to replace it)")
                (tmp / f"{name}.ext").write_text(
                    f"subjectAltName={san(addrs)}\nbasicConstraints=critical,CA:FALSE\n"
                    "keyUsage=critical,digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth,clientAuth\n"
                    "authorityKeyIdentifier=keyid\nsubjectKeyIdentifier=hash\n")
                _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-keyout", str(key),
                         "-out", str(tmp / f"{name}.csr"), "-subj", f"/CN={name}", "-config", _req_config(tmp),
                         cwd=tmp)
                _openssl("x509", "-req", "-in", str(tmp / f"{name}.csr"), "-CA", str(out / "ca.crt"), "-CAkey",
                         str(out / "ca.key"), "-CAcreateserial", "-CAserial", str(tmp / "ca.srl"), "-out", str(crt),
                         "-days", str(days), "-extfile", str(tmp / f"{name}.ext"), cwd=tmp)
                made[f"{name}.crt"], made[f"{name}.key"] = crt, key
    finally:
        os.umask(old)
    for p in made.values():
        p.chmod(0o600 if p.suffix == ".key" else 0o644)
    return made


def _req_config(tmp: Path) -> str:
    """A minimal openssl config (the system one may be missing or odd); v3_ca for the CA."""
    p = tmp / "req.cnf"
    if not p.exists():
        p.write_text("[req]\ndistinguished_name=dn\nprompt=no\n[dn]\n[v3_ca]\n"
                     "basicConstraints=critical,CA:TRUE,pathlen:0\nkeyUsage=critical,keyCertSign,cRLSign\n"
                     "subjectKeyIdentifier=hash\n")
    return str(p)


def run(args: argparse.Namespace) -> int:
    hosts = [parse_host(h) for h in args.host]
    names = [n for n, _ in hosts]
    if len(set(names)) != len(names):
        raise UserError(f"--host names must differ, got {names}")
    made = make_certs(args.out, hosts, args.days, args.ca_name, args.force)
    out = args.out.resolve()
    print(f"CA {out / 'ca.crt'} (keep {out / 'ca.key'} off the daemons' hosts); certificates: "
          + ", ".join(str(made[f"{n}.crt"]) for n in names))
    for n, addrs in hosts:
        print(f"\n# {n}: copy ca.crt, {n}.crt and {n}.key to the host at {addrs[0]}; in its TOML:\n[transport]\n"
              f'tls_cert = "{out / (n + ".crt")}"\ntls_key = "{out / (n + ".key")}"\ntls_ca = "{out / "ca.crt"}"\n'
              "mtls = true")
    return 0
