"""PNG figures for the simulator and the sweeps (matplotlib imported lazily: it is an optional extra)."""

from __future__ import annotations

import numpy as np

from common.errors import UserError
from common.io.plotting import tick_stride


def _plt():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover - depends on the install
        raise UserError("plots need matplotlib: pip install 'waveteleop[plot]'") from None
    return plt


def plot_run(batch, path: str, title: str = "") -> None:
    """Forces, velocities, positions, Delta and channel energy of a recorded single run."""
    plt = _plt()
    s, t = batch.series, batch.t
    fig, ax = plt.subplots(6, 1, figsize=(10, 13), sharex=True)
    ax[0].plot(t, s["F_h"][:, 0], "k:", lw=1, label="F_h operator")
    ax[0].plot(t, s["F_m"][:, 0], label="F_m master (reflected)")
    ax[0].plot(t, s["F_s"][:, 0], "--", label="F_s slave (PD)")
    ax[0].set_ylabel("force [N]")
    ax[1].plot(t, s["xdot_m"][:, 0], label="xdot_m")
    ax[1].plot(t, s["xdot_s"][:, 0], "--", label="xdot_s")
    ax[1].set_ylabel("velocity [m/s]")
    ax[2].plot(t, s["x_m"][:, 0], label="x_m")
    ax[2].plot(t, s["x_s"][:, 0], "--", label="x_s")
    ax[2].set_ylabel("position [m]")
    ax[3].plot(t, s["delta_u"][:, 0], label="Delta u (slave)")
    ax[3].plot(t, s["delta_v"][:, 0], label="Delta v (master)")
    ax[3].set_ylabel("Delta, eq. (5) [sqrt(W) s]")
    ax[4].plot(t, s["energy"][:, 0], label="channel energy E(t)")
    ax[4].axhline(0, color="k", lw=0.5)
    ax[4].set_ylabel("energy [J]")
    ax[5].plot(t, 1e3 * s["delay_m2s"][:, 0], lw=0.8, label="T m->s (age of held packet)")
    ax[5].plot(t, 1e3 * s["delay_s2m"][:, 0], lw=0.8, label="T s->m")
    ax[5].set_ylabel("delay [ms]")
    ax[5].set_xlabel("time [s]")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=7, loc="upper right")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_table(table, path: str) -> None:
    """Fig. 5 with b and sigma: (a) the cost surface over (delay, b) at the path's sigma, unstable cells
    marked, the b path drawn; (b) the b paths (all tasks and per task) and (c) the sigma paths over the
    forecast one-way delay."""
    plt = _plt()
    d = np.asarray(table.delays_s) * 1e3
    bs = np.asarray(table.bs)
    fig, axes = plt.subplots(1, 3, figsize=(17, 5.0))
    ax = axes[0]
    js = [int(np.argmin(np.abs(np.asarray(table.sigmas) - s))) for _, s in table.path]
    z = np.array([table.cost[i, :, js[i]] for i in range(len(d))])  # (D, B)
    im = ax.imshow(z.T, origin="lower", aspect="auto", cmap="viridis", extent=(-0.5, len(d) - 0.5, -0.5, len(bs) - 0.5))
    fig.colorbar(im, ax=ax, fraction=0.046, label="cost vs plain (1 = plain wave variables)")
    bad = np.asarray(table.unstable).any(axis=0)  # (D, B, S)
    ui, uj = np.nonzero(np.array([bad[i, :, js[i]] for i in range(len(d))]))
    ax.scatter(ui, uj, marker="x", color="red", s=18, lw=0.9, label="unstable")
    pj = [int(np.argmin(np.abs(np.log(bs) - np.log(b)))) for b, _ in table.path]
    ax.plot(range(len(d)), pj, "w-o", ms=4, lw=1.5, label="gain path (b)")
    kx = tick_stride(len(d))
    ax.set_xticks(range(len(d))[::kx], [f"{x:.0f}" for x in d[::kx]], rotation=45, fontsize=7)
    ax.set_yticks(range(len(bs)), [f"{x:g}" for x in bs], fontsize=7)
    ax.set_xlabel("forecast one-way delay T [ms]")
    ax.set_ylabel("wave impedance b [N s/m]")
    ax.set_title(f"(a) cost ({table.objective['name']} v{table.objective['version']}), at the path's sigma", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    for ax, k, lab in ((axes[1], 0, "(b) b path [N s/m]"), (axes[2], 1, "(c) sigma path [1/s]")):
        ax.plot(d, [p[k] for p in table.path], "k-o", lw=2, ms=4, label="all tasks (the default)")
        for name, path_ in table.task_paths.items():
            ax.plot(d, [p[k] for p in path_], "--.", lw=1, label=f"tuned for {name}")
        if k == 1:
            ax.plot(d, list(table.sigma_path), ":", color="grey", label="seed's sigma path (b = b_ref)")
        ax.set_xscale("log")
        ax.set_xlabel("forecast one-way delay T [ms]")
        ax.set_title(lab, fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[1].set_yscale("log")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_sweep_b(result: dict, path: str) -> None:
    """Fig. 4: force and velocity error against b, one line per delay."""
    plt = _plt()
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
    b = np.asarray(result["b"])
    for i, d in enumerate(result["delays_s"]):
        ax[0].plot(b, np.asarray(result["xdot_err"])[i], "o-", ms=3, label=f"T={d * 1e3:.0f} ms")
        ax[1].plot(b, np.asarray(result["F_err"])[i], "o-", ms=3, label=f"T={d * 1e3:.0f} ms")
    for a, lab in zip(ax, ("(a) velocity error max [m/s]", "(b) force error max [N]")):
        a.set_xscale("log")
        a.set_xlabel("wave impedance b [N s/m]")
        a.set_title(lab, fontsize=9)
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
