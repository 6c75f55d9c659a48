"""teleop sim / table / sweep-b run for real through the dispatcher."""

import json

import numpy as np

from app.cli import main


def test_sim_json_keys_and_plot(tmp_path, capsys):
    png = tmp_path / "run.png"
    rc = main(["sim", "--delay", "normal:100ms,20ms", "--loss", "0.02", "--sigma", "2", "--duration", "5",
               "--json", "--plot", str(png)])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0
    for k in ("F_err", "xdot_err", "F_rms", "xdot_rms", "pos_rms", "drift", "x_m_final", "x_s_final", "F_m_final",
              "F_s_final", "generated_u", "generated_v", "gen_power_mean", "stable", "verdict"):
        assert k in out
    assert out["stable"] is True and isinstance(out["verdict"], str)
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"


def test_sim_flags_change_the_physics(capsys):
    main(["sim", "--delay", "const:20ms", "--force", "4", "--wall-stiffness", "1000", "--wall-position", "0.1",
          "--duration", "12", "--json", "--b", "20"])
    out = json.loads(capsys.readouterr().out)
    assert abs(out["x_s_final"] - (0.1 + 4 / 1000)) < 2e-3
    assert abs(out["F_s_final"] - 4) < 0.05


def test_sim_unstable_exit_code(capsys):
    rc = main(["sim", "--delay", "iid:200ms,40ms", "--sigma", "300", "--duration", "4", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 1 and out["stable"] is False and out["verdict"].startswith("unstable")
    # too short a run for the delay: inconclusive, not an error
    rc = main(["sim", "--delay", "const:300ms", "--duration", "3", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["stable"] is False and out["verdict"].startswith("inconclusive")


def test_sim_task_and_loss_burst_flags(capsys):
    main(["sim", "--task", "free", "--delay", "steps:20ms@0s,150ms@2.5s,20ms@4s", "--duration", "9.6", "--json"])
    plain = json.loads(capsys.readouterr().out)
    main(["sim", "--task", "free", "--delay", "steps:20ms@0s,150ms@2.5s,20ms@4s", "--duration", "9.6", "--sigma", "4",
          "--json"])
    fed = json.loads(capsys.readouterr().out)
    assert plain["drift"] > 0.01 and fed["drift"] < 0.001  # sigma removes the drift of the delay step
    assert main(["sim", "--loss", "5%", "--loss-burst", "20", "--duration", "5", "--json"]) == 0
    capsys.readouterr()
    assert main(["sim", "--loss", "5%", "--loss-burst", "0.5"]) == 2


def test_sim_bad_delay_spec_is_a_clean_error(capsys):
    assert main(["sim", "--delay", "warp:9"]) == 2
    assert "bad delay spec" in capsys.readouterr().err


def test_sim_trace_delay(tmp_path, capsys):
    f = tmp_path / "tr.csv"
    f.write_text("t_s,rtt_ms\n" + "".join(f"{i * 0.5},{80 + 40 * (i % 3)}\n" for i in range(10)))
    assert main(["sim", "--delay", f"trace:{f}", "--duration", "5", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["stable"] is True
    (tmp_path / "bad.csv").write_text("t_s,rtt_ms\n0,abc\n")
    assert main(["sim", "--delay", f"trace:{tmp_path / 'bad.csv'}"]) == 2
    assert "bad.csv:2" in capsys.readouterr().err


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


def test_sweep_b_cli(tmp_path, capsys):
    out = tmp_path / "b.json"
    rc = main(["sweep-b", "--bs", "1,10,100", "--delays", "0.1", "--seeds", "1", "--duration", "3",
               "--out", str(out), "--plot", str(tmp_path / "fig4.png")])
    assert rc == 0
    r = json.loads(out.read_text())
    F, X = np.asarray(r["F_err"])[0], np.asarray(r["xdot_err"])[0]
    # b trades force matching against velocity matching (Fig. 4)
    assert F[0] < F[-1] and X[0] > X[-1]


def test_help_lists_subcommands(capsys):
    assert main([]) == 2
    text = capsys.readouterr().out
    for name in ("sim", "table", "sweep-b"):
        assert name in text


def test_sim_from_toml_with_flag_override(tmp_path, capsys):
    f = tmp_path / "sc.toml"
    f.write_text('b = 20.0\nduration = 3.0\n[operator]\namplitude = 3.0\n[m2s.delay]\nkind = "const"\nmean = 0.03\n'
                 '[wall]\nstiffness = 600.0\n')
    assert main(["sim", "--config", str(f), "--json", "--duration", "8"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["scenario"]["b"] == 20.0 and out["scenario"]["duration"] == 8.0
    assert abs(out["x_s_final"] - (0.05 + 3.0 / 600)) < 2e-3
    (tmp_path / "bad.toml").write_text("[wall]\nstifness = 3\n")
    assert main(["sim", "--config", str(tmp_path / "bad.toml")]) == 2
    assert "wall.stifness: unknown key" in capsys.readouterr().err
