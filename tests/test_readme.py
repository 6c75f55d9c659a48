"""The README and docs stay true to the tree: the layout table, the links, the roles."""

from __future__ import annotations

import re
import subprocess
import tomllib
from pathlib import Path

from common.io.config import load_config

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def _tracked_top() -> set[str]:
    out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True)
    if out.returncode != 0:  # not a git checkout (an sdist): the directories on disk
        return {p.name for p in ROOT.iterdir() if p.is_dir() and not p.name.startswith(".")}
    return {f.split("/")[0] for f in out.stdout.split() if "/" in f}


def test_layout_table_matches_the_tree():
    table = README[README.index("## Layout"):]
    table = table[:table.index("\n## ", 5)]
    # the first cell of each row: one or more `path`s
    cells = re.findall(r"^\| ([^|]*`[^|]*) \|", table, re.M)
    listed = {m.strip("/") for c in cells for m in re.findall(r"`([^`]+)`", c)}
    for p in listed:
        assert (ROOT / p).exists(), f"README layout lists {p}, which does not exist"
    tops = {p.split("/")[0] for p in listed}
    missing = {d for d in _tracked_top() if d not in tops and not d.endswith(".egg-info")}
    assert not missing, f"top-level directories missing from the README layout table: {sorted(missing)}"


def test_links_resolve():
    for doc in [ROOT / "README.md", ROOT / "deploy" / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", doc.read_text()):
            if "://" in target:
                continue
            assert (doc.parent / target).exists(), f"{doc.relative_to(ROOT)} links to missing {target}"


def test_quick_start_comes_first_and_is_short():
    heads = re.findall(r"^## (.+)$", README, re.M)
    assert heads[0] == "Quick start" and heads[1] == "Two hosts"
    quick = README[README.index("## Quick start"):README.index("## Two hosts")]
    assert len(quick.splitlines()) <= 50 and "make demo" in quick and "make test" in quick


def test_roles_are_the_same_everywhere():
    """The slave listens, the master connects: README, deploy configs and daemon defaults agree."""
    from master.daemon import MasterConfig
    from slave.daemon import SlaveConfig

    assert "the slave (robot host) listens" in README and "the master (operator host) connects" in README
    s = tomllib.loads((ROOT / "deploy" / "slave.toml").read_text())["transport"]
    m = tomllib.loads((ROOT / "deploy" / "master.toml").read_text())["transport"]
    assert s["listen"] and not s["connect"] and m["connect"]
    assert all(ep.split("/")[1].startswith("127.0.0.1:") for ep in m["listen"])  # the master: loopback only
    assert SlaveConfig().transport.listen and not SlaveConfig().transport.connect
    assert MasterConfig().transport.connect
    assert all("127.0.0.1:" in ep for ep in MasterConfig().transport.listen)
    port = lambda ep: ep.rsplit(":", 1)[1]  # noqa: E731
    assert port(s["listen"][0]) == port(m["connect"][0]) == "7447"
    # the echo responder: on the listen address ("auto"), at the port the master's prober dials by default
    from slave.daemon import echo_bind

    scfg = load_config(SlaveConfig, ROOT / "deploy" / "slave.toml", {})
    assert tomllib.loads((ROOT / "deploy" / "slave.toml").read_text())["echo"]["bind"] == "auto"
    assert echo_bind(scfg).endswith(f":{MasterConfig().probe.port}")
