"""``teleop predict TRACE...``: every predictor, causally, over each trace; per-trace and pooled scores."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from pathlib import Path

import numpy as np

from common.cli import UserError
from common.progress import Progress
from common.trace import Trace, TraceError, load_trace
from common.units import duration_arg, nonneg
from probe.evaluate import evaluate, score
from probe.predictors import DEFAULT_PREDICTOR, PREDICTOR_NAMES, Predictor, default_spec, make_predictor

METRICS = ("mae", "rmse", "p95", "mape", "within20")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("traces", nargs="+", metavar="TRACE",
                        help="canonical trace CSV (t_s,rtt_ms) or raw iputils ping output")
    parser.add_argument("--model", choices=("ar",), default="ar",
                        help="model family tuned by --order/--window/--refit (only 'ar' so far)")
    parser.add_argument("--order", type=nonneg(int, positive=True), default=24,
                        help="AR order; other than 24 adds a predictor 'arN' beside the seed's ar24")
    parser.add_argument("--window", type=nonneg(int, positive=True), default=None,
                        help="AR fitting window W in samples for every AR predictor (default 256)")
    parser.add_argument("--refit", type=nonneg(int, positive=True), default=None,
                        help="refit every K samples (default 1)")
    parser.add_argument("--horizon", type=nonneg(int, positive=True), default=1,
                        help="forecast H samples ahead (default 1)")
    parser.add_argument("--interval", type=duration_arg(allow_zero=False), default=None,
                        help="probe interval of ping output without -D, e.g. 1s or 200ms (default: inferred)")
    parser.add_argument("--json", action="store_true", help="machine-readable output")
    parser.add_argument("--plot", type=Path, default=None, metavar="OUT.png",
                        help="Fig. 3 (measured vs forecast, error) and Fig. 2 (AR coefficients), first trace")


def _ar_overrides(args: argparse.Namespace) -> dict:
    o = {}
    if args.window is not None:
        o["window"] = args.window
    if args.refit is not None:
        o["refit_every"] = args.refit
    return o


def build_predictors(args: argparse.Namespace) -> list[Predictor]:
    """Every registered predictor (AR ones with the CLI's window/refit), plus 'arN' if --order != 24."""
    ar = _ar_overrides(args)
    out: list[Predictor] = []
    try:
        for name in PREDICTOR_NAMES:
            spec = default_spec(name)
            if name == "adaptive":
                p = make_predictor(name)
                if ar:  # its AR members get the same window/refit as the stand-alone ones
                    p.members = [make_predictor(m.name, **ar) if hasattr(m.spec, "refit_every") else m
                                 for m in p.members]
                out.append(p)
            elif hasattr(spec, "refit_every"):
                out.append(make_predictor(name, **ar))
            else:
                out.append(make_predictor(name))
        if args.order != 24:
            spec = dataclasses.replace(default_spec("ar24"), order=args.order, **ar)
            out.append(make_predictor("ar24", spec=spec))
            out[-1].name = f"ar{args.order}"
    except (ValueError, TypeError) as e:
        raise UserError(str(e)) from None
    return out


def _clean(v: float) -> float | None:
    return None if v is None or not math.isfinite(v) else round(float(v), 6)


def run(args: argparse.Namespace) -> int:
    if args.horizon < 1:
        raise UserError(f"--horizon must be >= 1, got {args.horizon}")
    traces: list[Trace] = []
    try:
        for path in args.traces:
            traces.append(load_trace(path, args.interval))
    except TraceError as e:
        raise UserError(str(e)) from None
    build_predictors(args)  # validate the options before the long part
    result: dict = {"default": DEFAULT_PREDICTOR, "horizon": args.horizon, "traces": {}}
    pooled_x: list[np.ndarray] = []
    pooled_f: dict[str, list[np.ndarray]] = {}
    names: list[str] = []
    plot_data = None
    with Progress(len(traces), "predict") as bar:
        for k, (path, tr) in enumerate(zip(args.traces, traces, strict=True)):
            preds = build_predictors(args)
            names = [p.name for p in preds]
            coefs: list[np.ndarray] = []
            if k == 0 and args.plot is not None:
                seed = next(p for p in preds if p.name == "ar24")
                # Fig. 2: the AR(24) coefficients of each fitting window (one every W/4 samples).
                stride = max(seed.spec.window // 4, 1)

                def keep(p, stride=stride, coefs=coefs) -> None:
                    if (p.refits - 1) % stride == 0:
                        coefs.append(np.array(p.coef))

                seed.on_refit = keep
            scores, fc, mask = evaluate(tr.rtt_ms, preds, args.horizon)
            result["traces"][path] = {
                "samples": int(mask.sum()),
                "lost": int(np.isnan(tr.rtt_ms).sum()),
                "predictors": {n: {m: _clean(getattr(s, m)) for m in METRICS} for n, s in scores.items()},
            }
            pooled_x.append(np.where(mask, tr.rtt_ms, math.nan))
            for j, n in enumerate(names):
                pooled_f.setdefault(n, []).append(np.where(mask, fc[j], math.nan))
            if k == 0 and args.plot is not None:
                plot_data = (path, tr, fc, names, coefs)
            bar.update()
    x = np.concatenate(pooled_x)
    overall = {n: score(x, np.concatenate(pooled_f[n])) for n in names}
    result["overall"] = {
        "samples": int(next(iter(overall.values())).samples) if overall else 0,
        "predictors": {n: {m: _clean(getattr(s, m)) for m in METRICS} for n, s in overall.items()},
    }
    if args.plot is not None and plot_data is not None:
        _plot(args.plot, *plot_data)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        _print_table(result)
    return 0


def _print_table(result: dict) -> None:
    def block(title: str, entry: dict) -> None:
        print(f"{title}  ({entry['samples']} forecasts scored, horizon {result['horizon']})")
        print(f"  {'predictor':<14}{'MAE ms':>9}{'RMSE ms':>9}{'p95 ms':>9}{'MAPE %':>8}{'<=20% %':>9}")
        for n, s in entry["predictors"].items():
            mark = " *" if n == result["default"] else ""
            v = {m: math.nan if s[m] is None else s[m] for m in METRICS}
            cells = "".join(f"{v[m]:>9.3f}" for m in ("mae", "rmse", "p95"))
            print(f"  {n:<14}{cells}{v['mape']:>8.2f}{v['within20']:>9.2f}{mark}")

    for path, entry in result["traces"].items():
        block(path, entry)
    if len(result["traces"]) > 1:
        block("overall (pooled)", result["overall"])
    print(f"* default predictor: {result['default']}")


def _plot(out: Path, path: str, tr: Trace, fc: np.ndarray, names: list[str], coefs: list) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise UserError("--plot needs matplotlib: pip install 'waveteleop[plot]'") from None
    from common.plotting import robust_ylim

    t = np.asarray(tr.t_s, float)
    x = t - t[0] if len(t) else np.arange(len(tr))
    fig, ax = plt.subplots(3, 1, figsize=(11, 10), constrained_layout=True)
    ax[0].plot(x, tr.rtt_ms, "-", lw=0.8, color="k", label="measured")
    for n, style in ((DEFAULT_PREDICTOR, "--"), ("ar24", ":")):
        if n in names:
            ax[0].plot(x, fc[names.index(n)], style, lw=0.8, label=f"forecast {n}")
    ax[0].set(xlabel="time since the trace start [s]", ylabel="RTT [ms]",
              title=f"(Fig. 3a) measured vs forecast: {path}")
    robust_ylim(ax[0], tr.rtt_ms, *[fc[names.index(n)] for n in (DEFAULT_PREDICTOR, "ar24") if n in names])
    ax[0].legend(loc="upper right")
    for n in (DEFAULT_PREDICTOR, "ar24"):
        if n in names:
            with np.errstate(invalid="ignore"):
                ax[1].plot(x, 100 * (fc[names.index(n)] - tr.rtt_ms) / tr.rtt_ms, lw=0.6, label=n)
    ax[1].axhline(20, color="r", lw=0.8)
    ax[1].axhline(-20, color="r", lw=0.8)
    ax[1].set(xlabel="time since the trace start [s]", ylabel="error [% of measured]",
              title="(Fig. 3b) forecast error, +-20 % band")
    with np.errstate(invalid="ignore", divide="ignore"):
        robust_ylim(ax[1], *[100 * (fc[names.index(n)] - tr.rtt_ms) / tr.rtt_ms
                             for n in (DEFAULT_PREDICTOR, "ar24") if n in names])
    ax[1].legend(loc="upper right")
    if coefs:
        c = np.array(coefs)
        im = ax[2].imshow(c.T, aspect="auto", origin="lower", cmap="coolwarm",
                          extent=(0, len(c), 0.5, c.shape[1] + 0.5))
        fig.colorbar(im, ax=ax[2], label="a_i")
        ax[2].set(xlabel="fitting window (every W/4 samples)", ylabel="coefficient index i",
                  title="(Fig. 2) AR(24) coefficients a_i per fitting window")
    else:
        ax[2].text(0.5, 0.5, "trace too short for an AR(24) fit", ha="center", transform=ax[2].transAxes)
    try:
        fig.savefig(out, dpi=110)
    except OSError as e:
        raise UserError(f"cannot write {out}: {e.strerror or e}") from None
    finally:
        plt.close(fig)
