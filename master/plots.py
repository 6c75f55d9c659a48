"""PNG figures for the simulator and the sweeps (matplotlib imported lazily: it is an optional extra)."""

from __future__ import annotations

import numpy as np

from common.cli import UserError
from common.plotting import tick_stride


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
    """Fig. 5: velocity and force error over (T, sigma), unstable cells hatched, sigma-path marked."""
    plt = _plt()
    d = np.asarray(table.delays_s) * 1e3
    s = np.asarray(table.sigmas)
    fig, axes = plt.subplots(1, 3, figsize=(17, 5.2))
    panels = (("xdot_err", table.xdot_err, "(a) velocity error max [m/s]"),
              ("F_err", table.F_err, "(b) force error max [N]"),
              ("cost", None, f"(c) sigma-path objective: {table.objective['name']}"))
    from master.table import objective_values

    cost = objective_values(table.objective["name"], table.objective.get("weight", 0.5), table.F_err,
                            table.xdot_err, table.F_rms, table.xdot_rms)
    for ax, (_, grid, label) in zip(axes, panels):
        z = cost if grid is None else grid
        from matplotlib.colors import LogNorm

        z = np.asarray(z, float)
        im = ax.imshow(z.T, origin="lower", aspect="auto", cmap="viridis",
                       norm=LogNorm(vmin=max(z[z > 0].min(), 1e-9), vmax=z.max()) if (z > 0).any() else None,
                       extent=(-0.5, len(d) - 0.5, -0.5, len(s) - 0.5))
        fig.colorbar(im, ax=ax, fraction=0.046)
        ui, uj = np.nonzero(table.unstable)
        ax.scatter(ui, uj, marker="x", color="red", s=14, lw=0.8, label="unstable")
        path_j = [int(np.argmin(np.abs(s - p))) for p in table.sigma_path]
        ax.plot(range(len(d)), path_j, "w-o", ms=4, lw=1.5, label="sigma-path")
        kx, ky = tick_stride(len(d)), tick_stride(len(s))
        ax.set_xticks(range(len(d))[::kx], [f"{x:.0f}" for x in d[::kx]], rotation=45, fontsize=7)
        ax.set_yticks(range(len(s))[::ky], [f"{x:.2g}" for x in s[::ky]], fontsize=7)
        ax.set_xlabel("mean one-way delay T [ms]")
        ax.set_ylabel("sigma [1/s]")
        ax.set_title(label, fontsize=9)
    # one legend for the three panels, below them: inside a panel it covered the unstable markers
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=2, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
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
