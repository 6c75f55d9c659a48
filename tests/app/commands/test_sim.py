"""``teleop sim`` run for real through the dispatcher: its JSON, plot, exit codes, flags, TOML scenarios
and clean refusals."""

import json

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

