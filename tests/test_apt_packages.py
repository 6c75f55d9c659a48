"""The one list of system packages (deploy/apt-packages.txt) covers every tool the tests ask for.

A tool named in a ``require("tool")`` call but missing from the list would be installed on no fresh
CI machine, so the test needing it would fail there while passing on machines set up by hand (issue:
tcpdump). This reads every ``require(...)`` call in tests/ with the AST, so a new dependency cannot be
forgotten again.
"""

from __future__ import annotations

import ast
import subprocess
from pathlib import Path

from tests.conftest import APT_LIST, apt_packages, package_of

ROOT = Path(__file__).resolve().parent.parent


def required_tools() -> dict[str, set[str]]:
    """{tool: {test files that require it}} from every ``require("...")`` call under tests/."""
    out: dict[str, set[str]] = {}
    for path in (ROOT / "tests").rglob("*.py"):
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "require":
                for arg in node.args:
                    assert isinstance(arg, ast.Constant) and isinstance(arg.value, str), \
                        f"{path}:{node.lineno}: require() takes tool names as string literals"
                    out.setdefault(arg.value, set()).add(str(path.relative_to(ROOT)))
    return out


def test_every_required_tool_is_in_the_package_list():
    tools = required_tools()
    assert {"ip", "iptables", "ping", "tcpdump"} <= set(tools), "the AST scan no longer finds require() calls"
    unlisted = {t: sorted(files) for t, files in tools.items() if package_of(t) is None}
    assert not unlisted, f"tools required by tests but not in {APT_LIST.name}: {unlisted}"


def test_package_list_is_well_formed_and_read_by_ci():
    pkgs = apt_packages()
    assert "libnetfilter-queue-dev" in pkgs and "tcpdump" in pkgs
    assert all(p == p.lower() and " " not in p for p in pkgs)
    listed = subprocess.run([str(ROOT / "deploy" / "apt-packages.sh"), "list"], capture_output=True, text=True,
                            check=True).stdout.split()
    assert listed == list(pkgs)
    ci = (ROOT / ".ci" / "run").read_text()
    assert "deploy/apt-packages.sh install" in ci and "make test" in ci
