"""``teleop sweep-b`` run for real through the dispatcher: the Fig. 4 trade-off, and its refusals."""

import json

import numpy as np

from app.cli import main


def test_sweep_b_cli(tmp_path, capsys):
    out = tmp_path / "b.json"
    rc = main(["sweep-b", "--bs", "1,10,100", "--delays", "0.1", "--seeds", "1", "--duration", "3",
               "--out", str(out), "--plot", str(tmp_path / "fig4.png")])
    assert rc == 0
    r = json.loads(out.read_text())
    F, X = np.asarray(r["F_err"])[0], np.asarray(r["xdot_err"])[0]
    # b trades force matching against velocity matching (Fig. 4)
    assert F[0] < F[-1] and X[0] > X[-1]


def test_help_and_refusals(teleop, refused, tmp_path):
    rc, out, _ = teleop("sweep-b", "--help")
    assert rc == 0 and "--bs" in out and "--delays" in out and "--sigma" in out and "--b " not in out
    refused(["sweep-b", "--seeds", "0"], "must be > 0")
    refused(["sweep-b", "--out", str(tmp_path / "nodir" / "b.json")], "does not exist")
