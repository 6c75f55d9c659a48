"""``teleop predict TRACE...``: every predictor, causally, over each trace; per-trace and pooled scores."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from pathlib import Path

import numpy as np

from common.errors import UserError
from common.io.progress import Progress
from common.units import duration_arg, nonneg
from common.wire.trace import Trace, TraceError, load_trace
from probe.evaluate import evaluate_upper, score
from probe.predictors import DEFAULT_PREDICTOR, PREDICTOR_NAMES, Predictor, default_spec, make_predictor
from probe.synthetic import KINDS, synthetic_trace

METRICS = ("mae", "rmse", "p95", "mape", "within20", "coverage95", "width95")
# The issues' definition of a volatile path: RTT p95 / p5 >= 2.
VOLATILE_RATIO = 2.0
COVERAGE_BAND = (0.93, 0.97)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("traces", nargs="*", metavar="TRACE",
                        help="canonical trace CSV (t_s,rtt_ms), ping/fping output or irtt JSON")
    parser.add_argument("--synthetic", default=None, metavar="KIND[,KIND...]",
                        help=f"add synthetic paths (probe/synthetic.py: {', '.join(KINDS)}; 'all' = every kind)")
    parser.add_argument("--seeds", type=int, default=10, help="synthetic traces per kind (seeds 0..N-1, default 10)")
    parser.add_argument("--synthetic-interval", default="200ms",
                        help="probe interval of the synthetic traces, comma-separated for several (default 200ms)")
    parser.add_argument("--synthetic-duration", default="300s", help="length of each synthetic trace (default 300s)")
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


def _synthetic(args: argparse.Namespace) -> list[tuple[str, Trace]]:
    if not args.synthetic:
        return []
    from common.units import parse_duration

    kinds = KINDS if args.synthetic == "all" else tuple(k.strip() for k in args.synthetic.split(","))
    bad = [k for k in kinds if k not in KINDS]
    if bad:
        raise UserError(f"--synthetic: unknown kind {bad[0]!r}; known: {', '.join(KINDS)}, all")
    if args.seeds < 1:
        raise UserError(f"--seeds must be >= 1, got {args.seeds}")
    try:
        intervals = [parse_duration(v) for v in args.synthetic_interval.split(",")]
        duration = parse_duration(args.synthetic_duration)
        out = []
        for iv in intervals:
            for k in kinds:
                for seed in range(args.seeds):
                    out.append((f"synthetic:{k}:seed={seed}:interval={iv:g}s", synthetic_trace(k, duration, iv, seed)))
    except ValueError as e:
        raise UserError(f"--synthetic: {e}") from None
    return out


def path_class(rtt_ms: np.ndarray) -> tuple[str, float]:
    """("volatile" | "steady", RTT p95 / p5) of a trace (lost samples ignored)."""
    r = rtt_ms[np.isfinite(rtt_ms)]
    if r.size == 0:
        return "steady", math.nan
    p5 = float(np.percentile(r, 5))
    ratio = float(np.percentile(r, 95)) / p5 if p5 > 0 else math.inf
    return ("volatile" if ratio >= VOLATILE_RATIO else "steady"), ratio


def summarise_targets(result: dict) -> dict:
    """Issue 14's targets per path class: how often the default's MAE is below both last-value and
    SRTT, and how often its coverage95 lies in [0.93, 0.97] (same counts for every predictor)."""
    out: dict = {}
    for entry in result["traces"].values():
        preds = entry["predictors"]
        cls = out.setdefault(entry["class"], {"traces": 0, "beats_last_and_srtt": {}, "coverage95_in_band": {}})
        cls["traces"] += 1
        base = [preds[b]["mae"] for b in ("last", "srtt") if b in preds and preds[b]["mae"] is not None]
        for name, s in preds.items():
            wins = s["mae"] is not None and bool(base) and all(s["mae"] < b for b in base)
            cls["beats_last_and_srtt"][name] = cls["beats_last_and_srtt"].get(name, 0) + int(wins)
            c = s["coverage95"]
            ok = c is not None and COVERAGE_BAND[0] <= c <= COVERAGE_BAND[1]
            cls["coverage95_in_band"][name] = cls["coverage95_in_band"].get(name, 0) + int(ok)
    return out


def run(args: argparse.Namespace) -> int:
    if args.horizon < 1:
        raise UserError(f"--horizon must be >= 1, got {args.horizon}")
    traces: list[Trace] = []
    try:
        for path in args.traces:
            traces.append(load_trace(path, args.interval))
    except TraceError as e:
        raise UserError(str(e)) from None
    synth = _synthetic(args)
    if not traces and not synth:
        raise UserError("give at least one TRACE or --synthetic KIND")
    labels = list(args.traces) + [lbl for lbl, _ in synth]
    traces += [tr for _, tr in synth]
    build_predictors(args)  # validate the options before the long part
    result: dict = {"default": DEFAULT_PREDICTOR, "horizon": args.horizon, "traces": {}}
    pooled_x: list[np.ndarray] = []
    pooled_f: dict[str, list[np.ndarray]] = {}
    pooled_u: dict[str, list[np.ndarray]] = {}
    names: list[str] = []
    plot_data = None
    with Progress(len(traces), "predict") as bar:
        for k, (path, tr) in enumerate(zip(labels, traces, strict=True)):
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
            scores, fc, upper, mask = evaluate_upper(tr.rtt_ms, preds, args.horizon)
            cls, ratio = path_class(tr.rtt_ms)
            result["traces"][path] = {
                "samples": int(mask.sum()),
                "lost": int(np.isnan(tr.rtt_ms).sum()),
                "class": cls,
                "p95_p5": _clean(ratio),
                "predictors": {n: {m: _clean(getattr(s, m)) for m in METRICS} for n, s in scores.items()},
            }
            pooled_x.append(np.where(mask, tr.rtt_ms, math.nan))
            for j, n in enumerate(names):
                pooled_f.setdefault(n, []).append(np.where(mask, fc[j], math.nan))
                pooled_u.setdefault(n, []).append(upper[j])
            if k == 0 and args.plot is not None:
                plot_data = (path, tr, fc, names, coefs)
            bar.update()
    x = np.concatenate(pooled_x)
    overall = {n: score(x, np.concatenate(pooled_f[n]), np.concatenate(pooled_u[n])) for n in names}
    result["overall"] = {
        "samples": int(next(iter(overall.values())).samples) if overall else 0,
        "predictors": {n: {m: _clean(getattr(s, m)) for m in METRICS} for n, s in overall.items()},
    }
    result["targets"] = summarise_targets(result)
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
        print(f"  {'predictor':<14}{'MAE ms':>9}{'RMSE ms':>9}{'p95 ms':>9}{'MAPE %':>8}{'<=20% %':>9}"
              f"{'cov95':>7}{'width ms':>9}")
        for n, s in entry["predictors"].items():
            mark = " *" if n == result["default"] else ""
            v = {m: math.nan if s[m] is None else s[m] for m in METRICS}
            cells = "".join(f"{v[m]:>9.3f}" for m in ("mae", "rmse", "p95"))
            print(f"  {n:<14}{cells}{v['mape']:>8.2f}{v['within20']:>9.2f}{v['coverage95']:>7.3f}"
                  f"{v['width95']:>9.3f}{mark}")

    for path, entry in result["traces"].items():
        block(path, entry)
    if len(result["traces"]) > 1:
        block("overall (pooled)", result["overall"])
    d = result["default"]
    for cls, t in result["targets"].items():
        rel = ">=" if cls == "volatile" else "<"
        print(f"{cls} paths (RTT p95/p5 {rel} {VOLATILE_RATIO:g}): {t['traces']} traces; "
              f"{d} beats last and srtt on {t['beats_last_and_srtt'].get(d, 0)}, coverage95 in "
              f"[{COVERAGE_BAND[0]}, {COVERAGE_BAND[1]}] on {t['coverage95_in_band'].get(d, 0)}")
    print(f"* default predictor: {result['default']}")


def _plot(out: Path, path: str, tr: Trace, fc: np.ndarray, names: list[str], coefs: list) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise UserError("--plot needs matplotlib: pip install 'waveteleop[plot]'") from None
    from common.io.plotting import robust_ylim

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
