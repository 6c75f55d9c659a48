"""``teleop table`` run for real through the dispatcher: the gain table JSON and Fig. 5, and its refusals."""

import json

import numpy as np

from app.cli import main
from app.commands.table import _floats


def test_table_cli_writes_json_and_plot(tmp_path, capsys):
    out, png = tmp_path / "t.json", tmp_path / "fig5.png"
    rc = main(["table", "--delays", "50ms,300ms", "--bs", "4,14", "--sigmas", "0,2", "--seeds", "1", "--duration", "3s",
               "--out", str(out), "--plot", str(png), "--json", "--no-progress", "--workers", "1"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    t = json.loads(out.read_text())
    assert t["schema_version"] == 2 and len(t["path"]) == 2 and np.asarray(t["unstable"]).shape == (3, 2, 2, 2)
    assert t["objective"]["name"] == "equal-weight-rms" and t["objective"]["version"] == 1
    assert summary["path"] == t["path"] and set(t["task_paths"]) == {"wall", "free", "cycle"}
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_list_grammar_of_the_sweep_axes():
    assert _floats("1,2.5") == (1.0, 2.5) and _floats("lin:0:1:3") == (0.0, 0.5, 1.0)
    assert _floats("geom:1:4:3") == (0.0, 1.0, 2.0, 4.0)  # geom prepends sigma = 0


def test_help_and_refusals(teleop, refused, tmp_path):
    rc, out, _ = teleop("table", "--help")
    assert rc == 0 and all(f in out for f in ("--delays", "--bs", "--sigmas", "--tasks", "--steps", "--plot"))
    refused(["table", "--bs", "4,ten"], "not a list of numbers: '4,ten'")
    refused(["table", "--tasks", "dance", "--out", str(tmp_path / "t.json")], "dance")
    assert not (tmp_path / "t.json").exists()
