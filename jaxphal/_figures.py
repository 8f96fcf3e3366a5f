"""Matplotlib analogues of the paper's figures for one simulated case (Figs. 6-21)."""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.animation import FuncAnimation, PillowWriter  # noqa: E402
from matplotlib.ticker import NullFormatter  # noqa: E402

MM = 1e3
_AXES = "xyz"
# The plane of each motion: radial view (flexion, Fig. 5), volar view (adduction,
# Fig. 11); otherwise the distal view (circumduction, Fig. 18).
_PLANES = {"flexion": ((0, 1), "radial"), "adduction": ((2, 1), "volar")}


def _np(traj):
    import jax

    return jax.tree_util.tree_map(np.asarray, traj)


def _save(fig, path: Path) -> None:
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def desired_angle(traj, path: Path, kind: str) -> None:
    """Figs. 6 / 12 / 17: the commanded angle."""
    fig, ax = plt.subplots(figsize=(6, 3.2))
    ax.plot(traj.t, np.degrees(traj.desired_angle))
    label = {"circumduction": r"$\theta_c$"}.get(kind, r"$\theta_d$")
    ax.set(xlabel="t [s]", ylabel=f"{label} [deg]", title=f"Desired angle ({kind})")
    ax.grid(alpha=0.3)
    _save(fig, path)


def _draw_pose(ax, traj, i, n_mtu, alpha=1.0, tendons=True):
    for name, style in (("virtual", "--"), ("real", "-")):
        com, tip = getattr(traj, f"{name}_com")[i], getattr(traj, f"{name}_tip")[i]
        base = 2 * com - tip
        seg = np.stack([base, tip]) * MM
        ax.plot(seg[:, 0], seg[:, 2], seg[:, 1], style, lw=3 if name == "real" else 1.5,
                color="C0" if name == "real" else "C1", alpha=alpha)
    if tendons:
        for k in range(n_mtu):
            seg = np.stack([traj.origins[k], traj.insertion[i, k]]) * MM
            ax.plot(seg[:, 0], seg[:, 2], seg[:, 1], color=f"C{k + 2}", lw=0.8, alpha=alpha)


def _setup_3d(ax):
    ax.set(xlabel="X0 [mm]", ylabel="Z0 [mm]", zlabel="Y0 [mm]")
    ax.set_xlim(-30, 30)
    ax.set_ylim(-30, 30)
    ax.set_zlim(0, 45)


def postures(traj, path: Path, kind: str, n_poses: int = 7) -> None:
    """Figs. 7 / 13 / 18: postures of both phalanges in 3-D, with the tendons."""
    idx = np.linspace(0, len(traj.t) - 1, n_poses).astype(int)
    fig = plt.figure(figsize=(12, 5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    fig.subplots_adjust(wspace=0.3)
    n_mtu = traj.q_se.shape[1]
    for j, i in enumerate(idx):
        _draw_pose(ax, traj, i, n_mtu, alpha=0.35 + 0.65 * j / max(len(idx) - 1, 1))
    tip = traj.desired_tip * MM
    ax.plot(tip[:, 0], tip[:, 2], tip[:, 1], ":", color="k", lw=1, label="desired tip path")
    _setup_3d(ax)
    ax.set_title("Postures: real (solid), virtual (dashed), tendons")
    ax.legend(loc="upper left", fontsize=8)
    (i, j), view = _PLANES.get(kind, ((0, 2), "distal"))
    ax2 = fig.add_subplot(1, 2, 2)
    for name, style in (("virtual_tip", "--"), ("real_tip", "-"), ("desired_tip", ":")):
        p = getattr(traj, name) * MM
        ax2.plot(p[:, i], p[:, j], style, label=name.replace("_", " "))
    ax2.set(xlabel=f"{'XYZ'[i]}0 [mm]", ylabel=f"{'XYZ'[j]}0 [mm]", aspect="equal",
            title=f"Tip paths, {view} view")
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3)
    _save(fig, path)


def com(traj, path: Path) -> None:
    """Figs. 8 / 14 / 19: COM of the virtual and the real phalange."""
    fig, axes = plt.subplots(3, 1, figsize=(7, 6), sharex=True)
    for k, ax in enumerate(axes):
        ax.plot(traj.t, traj.virtual_com[:, k] * MM, "--", label="virtual")
        ax.plot(traj.t, traj.real_com[:, k] * MM, "-", lw=1, label="real")
        ax.set_ylabel(f"{_AXES[k]}_C [mm]")
        ax.grid(alpha=0.3)
    axes[0].legend()
    axes[0].set_title("Centre of mass")
    axes[-1].set_xlabel("t [s]")
    _save(fig, path)


def _per_mtu(axes_col, t, rows, mtus):
    for ax, (data, label) in zip(axes_col, rows):
        for k in mtus:
            ax.plot(t, data[:, k], label=f"MTU {k + 1}")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)


def _split(n):
    half = (n + 1) // 2
    return [range(0, half), range(half, n)]


def mtc_se(traj, path: Path) -> None:
    """Figs. 9 / 15 / 20: MTC forces, SE extensions and SE forces (MTUs in two columns)."""
    n = traj.q_se.shape[1]
    fig, axes = plt.subplots(3, 2, figsize=(11, 7.5), sharex=True)
    rows = [(traj.f_cf, "F_CF [N]"), (traj.q_se * 1e6, "q_SE [um]"), (traj.f_se, "F_SE [N]")]
    for col, mtus in enumerate(_split(n)):
        _per_mtu(axes[:, col], traj.t, rows, mtus)
        axes[-1, col].set_xlabel("t [s]")
    fig.suptitle("MTC forces, SE extensions, SE forces on the phalange")
    _save(fig, path)


def pe(traj, path: Path) -> None:
    """Figs. 10 / 16 / 21: PE extensions and PE forces."""
    n = traj.q_se.shape[1]
    fig, axes = plt.subplots(2, 2, figsize=(11, 5.5), sharex=True)
    rows = [(traj.q_pe * MM, "q_PE [mm]"), (traj.f_pe, "F_PE [N]")]
    for col, mtus in enumerate(_split(n)):
        _per_mtu(axes[:, col], traj.t, rows, mtus)
        axes[-1, col].set_xlabel("t [s]")
    fig.suptitle("PE extensions and forces")
    _save(fig, path)


def energy(traj, path: Path) -> None:
    """Energy accounts: work in, stored, dissipated, and the balance residual."""
    e = traj.energy
    tot = lambda d: sum(v.reshape(len(traj.t), -1).sum(1) for v in d.values())  # noqa: E731
    stored = tot(e.stored)
    fig, axes = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    axes[0].plot(traj.t, tot(e.input) * 1e3, label="work in (drive + MTCs)")
    axes[0].plot(traj.t, (stored - stored[0]) * 1e3, label="stored - stored(0)")
    axes[0].plot(traj.t, tot(e.dissipated) * 1e3, label="dissipated")
    axes[0].set_ylabel("energy [mJ]")
    axes[0].legend(fontsize=8)
    axes[1].plot(traj.t, e.residual * 1e3)
    axes[1].set(ylabel="residual [mJ]", xlabel="t [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].set_title("Energy balance")
    _save(fig, path)


def animation(traj, path: Path, frames: int = 60) -> None:
    """GIF of both phalanges and the tendons over the run."""
    idx = np.linspace(0, len(traj.t) - 1, frames).astype(int)
    fig = plt.figure(figsize=(5, 5))
    ax = fig.add_subplot(projection="3d")
    n_mtu = traj.q_se.shape[1]

    def draw(j):
        ax.cla()
        _setup_3d(ax)
        _draw_pose(ax, traj, idx[j], n_mtu)
        ax.set_title(f"t = {traj.t[idx[j]]:.1f} s")

    anim = FuncAnimation(fig, draw, frames=len(idx))
    anim.save(path, writer=PillowWriter(fps=12))
    plt.close(fig)


def loss_curve(losses, path: Path, label: str) -> None:
    """Objective against optimisation step."""
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(np.arange(len(losses)), losses, "o-", ms=3)
    ax.set(xlabel="step", ylabel="objective", title=label)
    if (losses > 0).all():
        ax.set_yscale("log")
    ax.grid(alpha=0.3, which="both")
    _save(fig, path)


def tip_paths(before, after, path: Path, kind: str) -> None:
    """Desired tip path against the real tip before and after tuning (plane of motion)."""
    (i, j), view = _PLANES.get(kind, ((0, 2), "distal"))
    fig, ax = plt.subplots(figsize=(6, 5))
    ax.plot(*(before.desired_tip[:, [i, j]] * MM).T, ":", color="k", label="desired path")
    ax.plot(*(before.real_tip[:, [i, j]] * MM).T, "-", label="real tip, nominal")
    ax.plot(*(after.real_tip[:, [i, j]] * MM).T, "-", label="real tip, optimised")
    if np.abs(after.command_tip - after.desired_tip).max() > 0:
        ax.plot(*(after.command_tip[:, [i, j]] * MM).T, "--", lw=1, label="optimised command")
    rms = lambda tr: np.sqrt(np.mean(np.sum((tr.real_tip - tr.desired_tip) ** 2, 1))) * MM  # noqa: E731
    ax.set(xlabel=f"{'XYZ'[i]}0 [mm]", ylabel=f"{'XYZ'[j]}0 [mm]", aspect="equal",
           title=f"Tip vs desired path ({view} view): RMS {rms(before):.3g} -> {rms(after):.3g} mm")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    _save(fig, path)


def sensitivity_bars(rows, metrics, path: Path, values, top: int = 12) -> None:
    """Horizontal bars of d log metric / d log parameter, largest first, one panel per metric."""
    fig, axes = plt.subplots(1, len(metrics), figsize=(5 * len(metrics), 0.35 * top + 1.5))
    for ax, m in zip(np.atleast_1d(axes), metrics):
        key = f"elasticity_{m}"
        best = sorted(rows, key=lambda r: -abs(r[key]))[:top][::-1]
        ax.barh([r["parameter"] for r in best], [r[key] for r in best],
                color=["C3" if r[key] > 0 else "C0" for r in best])
        ax.set(title=f"{m} = {values[m]:.3g}", xlabel="d log metric / d log parameter")
        ax.axvline(0, color="k", lw=0.5)
        ax.tick_params(axis="y", labelsize=7)
    fig.tight_layout()
    _save(fig, path)


SWEEP_METRICS = ("tracking_rms_mm", "tip_max_mm", "effort", "steps")


def sweep_figures(table, paths, out: Path, factorial: bool) -> list[str]:
    """Line plots of the metrics against one swept parameter, or heat maps over a
    two-parameter factorial grid (failed members blank, marked x). Returns file names."""
    ok = table["status"] == "ok"
    if len(paths) == 1 or (len(paths) == 2 and not factorial):
        x = table[paths[0]]
        order = np.argsort(x)
        fig, axes = plt.subplots(len(SWEEP_METRICS), 1, figsize=(6, 2.2 * len(SWEEP_METRICS)),
                                 sharex=True)
        for ax, name in zip(axes, SWEEP_METRICS):
            y = np.where(ok, table[name], np.nan)[order]
            ax.plot(x[order], y, "o-", ms=3)
            ax.plot(x[order][~ok[order]], np.zeros((~ok).sum()), "rx", label="failed")
            ax.set(ylabel=name)
            ax.grid(alpha=0.3)
        axes[-1].set(xlabel=paths[0])
        if _log_spaced(x):
            axes[-1].set_xscale("log")
        _save(fig, out / "sweep_lines.png")
        return ["sweep_lines.png"]
    if len(paths) != 2:
        return []  # three or more axes: the CSV holds everything, no figure fits
    xs, ys = np.unique(table[paths[0]]), np.unique(table[paths[1]])
    ix = np.searchsorted(xs, table[paths[0]])
    iy = np.searchsorted(ys, table[paths[1]])
    fig, axes = plt.subplots(2, 2, figsize=(10, 8))
    for ax, name in zip(axes.ravel(), SWEEP_METRICS):
        grid = np.full((ys.size, xs.size), np.nan)
        grid[iy[ok], ix[ok]] = table[name][ok]
        mesh = ax.pcolormesh(_edges(xs), _edges(ys), grid, shading="flat", cmap="viridis",
                             norm=_norm(grid))
        ax.plot(table[paths[0]][~ok], table[paths[1]][~ok], "rx", ms=6)
        fig.colorbar(mesh, ax=ax, label=name)
        ax.set(xlabel=paths[0], ylabel=paths[1], title=name)
        for axis, v in (("x", xs), ("y", ys)):
            if _log_spaced(v):
                getattr(ax, f"set_{axis}scale")("log")
                getattr(ax, f"{axis}axis").set_minor_formatter(NullFormatter())
    fig.tight_layout()
    _save(fig, out / "sweep_heatmap.png")
    return ["sweep_heatmap.png"]


def _log_spaced(v) -> bool:
    v = np.unique(v)
    if v.size < 3 or (v <= 0).any():
        return False
    return np.allclose(np.diff(np.log(v)), np.log(v[1] / v[0]), rtol=1e-6)


def _edges(v):
    """Cell edges around sorted centres v (geometric midpoints when log-spaced)."""
    if v.size == 1:
        return np.array([v[0] * 0.9, v[0] * 1.1]) if v[0] else np.array([-0.5, 0.5])
    f = np.log if _log_spaced(v) else (lambda a: a)
    g = np.exp if _log_spaced(v) else (lambda a: a)
    c = f(v)
    mid = (c[1:] + c[:-1]) / 2
    return g(np.concatenate([[2 * c[0] - mid[0]], mid, [2 * c[-1] - mid[-1]]]))


def _norm(grid):
    from matplotlib.colors import LogNorm

    finite = grid[np.isfinite(grid)]
    if finite.size and (finite > 0).all() and finite.max() > 20 * finite.min():
        return LogNorm(finite.min(), finite.max())
    return None


def write_all(
    traj, out: str | os.PathLike, kind: str, gif: bool = True, progress: bool = False
) -> list[str]:
    """Write every figure of a case into `out`; returns the file names."""
    from tqdm import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    traj = _np(traj)
    names = {
        "desired_angle.png": lambda p: desired_angle(traj, p, kind),
        "postures.png": lambda p: postures(traj, p, kind),
        "com.png": lambda p: com(traj, p),
        "mtc_se.png": lambda p: mtc_se(traj, p),
        "pe.png": lambda p: pe(traj, p),
    }
    if traj.energy is not None:
        names["energy.png"] = lambda p: energy(traj, p)
    if gif:
        names["animation.gif"] = lambda p: animation(traj, p)
    for name in tqdm(names, desc="figures", disable=not progress, leave=False):
        names[name](out / name)
    return list(names)
