"""Matplotlib analogues of the paper's figures for one simulated case (Figs. 6-21).

Object-oriented matplotlib only (a `Figure` on its own Agg canvas, no pyplot state),
imported inside the functions so that importing this module stays cheap. The 3-D
scenes (postures, animation) are projected onto a fixed orthographic camera and drawn
as 2-D lines by `draw_posture`, which an env renderer can reuse on any Axes.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

MM = 1e3
DPI = 110
_AXES = "xyz"
# The plane of each motion: radial view (flexion, Fig. 5), volar view (adduction,
# Fig. 11); otherwise the distal view (circumduction, Fig. 18).
_PLANES = {
    "flexion": ((0, 1), "radial"),
    "adduction": ((2, 1), "volar"),
    "joints": ((0, 1), "radial"),  # the finger flexes in the X0-Y0 plane
    "periodic": ((0, 1), "radial"),
}
# Views of {0} as 2 x 3 matrices: rows are the screen's right and up directions. The
# planar ones look along an axis of {0}; "oblique" is matplotlib's default 3-D camera
# (azimuth -60 deg, elevation 30 deg) on the axes (X0, Z0, Y0), orthographic.
_AZ, _EL = np.radians(-60.0), np.radians(30.0)
VIEWS = {
    "radial": np.array([[1.0, 0, 0], [0, 1, 0]]),
    "volar": np.array([[0, 0, 1.0], [0, 1, 0]]),
    "distal": np.array([[1.0, 0, 0], [0, 0, 1]]),
    "oblique": np.array(
        [
            [-np.sin(_AZ), 0.0, np.cos(_AZ)],
            [-np.cos(_AZ) * np.sin(_EL), np.cos(_EL), -np.sin(_AZ) * np.sin(_EL)],
        ]
    ),
}
_LABELS = {"radial": ("X0", "Y0"), "volar": ("Z0", "Y0"), "distal": ("X0", "Z0")}


def _np(traj):
    import jax

    return jax.tree_util.tree_map(np.asarray, traj)


def _figure(figsize, nrows=None, ncols=1, adjust=None, dpi=None, **kw):
    """A Figure on its own Agg canvas, with fig.subplots(nrows, ncols, **kw) when nrows
    is given; `adjust` are fixed subplots_adjust margins (no tight bbox: one draw)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    if adjust:
        fig.subplots_adjust(**adjust)
    if nrows is None:
        return fig
    return fig, fig.subplots(nrows, ncols, **kw)


def _save(fig, path: Path, tight: bool = False) -> None:
    fig.savefig(path, dpi=DPI, bbox_inches="tight" if tight else None)


def desired_angle(traj, path: Path, kind: str) -> None:
    """Figs. 6 / 12 / 17: the commanded angle."""
    fig, ax = _figure((6, 3.2), 1, adjust=dict(left=0.11, right=0.97, bottom=0.15, top=0.9))
    if traj.desired_angle.ndim == 1:
        ax.plot(traj.t, np.degrees(traj.desired_angle))
    else:  # joint paths: desired (dotted) and real joint angles, per joint and axis
        want = np.broadcast_to(traj.desired_angle, traj.real_angle.shape)
        c = 0
        for k in range(want.shape[1]):
            for a in range(3):
                if np.abs(want[:, k, a]).max() > 0:
                    ax.plot(traj.t, np.degrees(want[:, k, a]), ":", color=f"C{c}")
                    ax.plot(
                        traj.t,
                        np.degrees(traj.real_angle[:, k, a]),
                        "-",
                        lw=1,
                        color=f"C{c}",
                        label=f"joint {k + 1}, {'xyz'[a]}",
                    )
                    c += 1
        ax.legend(fontsize=7, ncol=2)
    label = {"circumduction": r"$\theta_c$"}.get(kind, r"$\theta_d$")
    title = (
        f"Desired angle ({kind})"
        if traj.desired_angle.ndim == 1
        else "Joint angles: desired (dotted), real"
    )
    ax.set(xlabel="t [s]", ylabel=f"{label} [deg]", title=title)
    ax.grid(alpha=0.3)
    _save(fig, path)


# --- 3-D scenes on a fixed camera --------------------------------------------------------


def view_matrix(view="oblique") -> np.ndarray:
    """The 2 x 3 projection of {0} onto the screen for a view name (`VIEWS`) or a matrix."""
    if isinstance(view, str):
        return VIEWS[view]
    m = np.asarray(view, float)
    if m.shape != (2, 3):
        raise ValueError(f"a view matrix has shape (2, 3), not {m.shape}")
    return m


def _proj(m, points_m):
    """Screen coordinates [mm] of points in {0} [m]: (..., 3) -> (2, ...)."""
    return np.tensordot(m, np.asarray(points_m, float) * MM, axes=([1], [-1]))


def posture_axes(ax, view="oblique", length: float = 0.04, fontsize: float = 7) -> None:
    """Fixed axes for `draw_posture`, sized for a phalange of `length` [m]: for a planar
    view ("radial", "volar", "distal") ordinary axes at equal aspect; for "oblique" (or
    a 2 x 3 matrix) a drawn box (floor grid at Y0 = 0, two back walls, ticks) with the
    matplotlib axes hidden, so that no 3-D axes has to be drawn."""
    w, h = 0.75 * length * MM, 1.125 * length * MM  # +-30 mm across, 45 mm up for l = 40 mm
    if isinstance(view, str) and view in _LABELS:
        a, b = _LABELS[view]
        ax.set_xlim(-w, w)
        ax.set_ylim(*((-0.15 * h, h) if b == "Y0" else (-w, w)))
        ax.set_aspect("equal")
        ax.set_xlabel(f"{a} [mm]", fontsize=fontsize + 1)
        ax.set_ylabel(f"{b} [mm]", fontsize=fontsize + 1)
        ax.tick_params(labelsize=fontsize)
        ax.grid(alpha=0.3)
        return
    m = view_matrix(view)
    step = 10.0 * round(w / 30.0) or 10.0
    ticks = np.arange(np.ceil(-w / step) * step, w + 1e-9, step)
    yticks = np.arange(0.0, h + 1e-9, step * 1.5)

    def line(p, q, **kw):
        (x0, x1), (y0, y1) = _proj(m, np.stack([p, q]) / MM)
        ax.plot([x0, x1], [y0, y1], **kw)

    grid = dict(color="0.85", lw=0.6, zorder=0)
    edge = dict(color="0.55", lw=0.8, zorder=0)
    for v in ticks:  # floor Y0 = 0 and the back walls X0 = -w, Z0 = +w
        line((v, 0, -w), (v, 0, w), **grid)
        line((-w, 0, v), (w, 0, v), **grid)
        line((-w, 0, v), (-w, h, v), **grid)
        line((v, 0, w), (v, h, w), **grid)
    for y in yticks:
        line((-w, y, -w), (-w, y, w), **grid)
        line((-w, y, w), (w, y, w), **grid)
    for p, q in (
        ((-w, 0, -w), (w, 0, -w)),
        ((w, 0, -w), (w, 0, w)),
        ((w, 0, w), (w, h, w)),
        ((-w, 0, w), (w, 0, w)),
        ((-w, 0, -w), (-w, 0, w)),
        ((-w, 0, w), (-w, h, w)),
    ):
        line(p, q, **edge)
    txt = dict(fontsize=fontsize, color="0.3")
    off = 0.12 * w
    for v in ticks:
        x, y = _proj(m, np.array([v, 0, -w - off]) / MM)
        ax.text(x, y, f"{v:.0f}", ha="right", va="top", **txt)
        x, y = _proj(m, np.array([w + off, 0, v]) / MM)
        ax.text(x, y, f"{v:.0f}", ha="left", va="top", **txt)
    for y in yticks:
        x, yy = _proj(m, np.array([w + 0.5 * off, y, w]) / MM)
        ax.text(x, yy, f"{y:.0f}", ha="left", va="center", **txt)
    lab = dict(fontsize=fontsize + 1, color="0.2")
    x, y = _proj(m, np.array([0, 0, -w - 3.5 * off]) / MM)
    ax.text(x, y, "X0 [mm]", ha="right", va="top", **lab)
    x, y = _proj(m, np.array([w + 3.5 * off, 0, 0]) / MM)
    ax.text(x, y, "Z0 [mm]", ha="left", va="top", **lab)
    x, y = _proj(m, np.array([w + 3.5 * off, h / 2, w]) / MM)
    ax.text(x, y, "Y0 [mm]", ha="left", va="center", rotation=90, **lab)
    corners = np.array([[sx, sy, sz] for sx in (-w, w) for sy in (0, h) for sz in (-w, w)])
    xy = _proj(m, corners / MM)
    pad = 0.3 * w
    ax.set_xlim(xy[0].min() - pad, xy[0].max() + 1.3 * pad)
    ax.set_ylim(xy[1].min() - 1.3 * pad, xy[1].max() + 0.2 * pad)
    ax.set_aspect("equal")
    ax.set_axis_off()


def draw_posture(
    ax,
    base,
    tip,
    origins,
    insertions,
    *,
    virtual_base=None,
    virtual_tip=None,
    forces=None,
    f_scale=None,
    target=None,
    paths=None,
    view="oblique",
    alpha=1.0,
    artists=None,
    animated=False,
    labels=False,
) -> dict:
    """Draw one posture into a 2-D matplotlib Axes, from plain arrays in {0} [m]: the
    real phalange base -> tip (solid; (N, 3) arrays: every segment of a chain),
    optionally the virtual one (dashed), the tendons origin H_i -> insertion P_i, or
    through the points of `paths` (n, p, 3) where given (MTU i in colour C{i+2};
    with `forces` [N] their width
    and opacity grow with forces / f_scale, f_scale defaulting to max(forces)), the
    origins as squares and an optional target point (x). Drawn in mm, projected by
    `view` (a `VIEWS` name or a 2 x 3 matrix); `posture_axes` sets up matching axes.

    Returns a dict of the artists. Pass it back as `artists` to move them to a new
    posture (set_data, no new artists): the cheap path for animations. With
    `animated=True` the artists are left out of canvas.draw() (for blitting)."""
    m = view_matrix(view)
    origins, insertions = np.asarray(origins, float), np.asarray(insertions, float)
    paths = np.stack([origins, insertions], axis=1) if paths is None else np.asarray(paths)
    n = len(origins)
    if forces is None:
        shade = np.ones(n)
    else:
        f = np.asarray(forces, float)
        scale = float(f_scale) if f_scale else float(np.max(np.abs(f))) or 1.0
        shade = np.clip(f / scale, 0.0, 1.0)
    if artists is None:
        kw = dict(animated=animated)
        artists = {
            "tendons": [
                ax.plot(
                    [],
                    [],
                    color=f"C{k + 2}",
                    solid_capstyle="round",
                    label=f"MTU {k + 1}" if labels else None,
                    **kw,
                )[0]
                for k in range(n)
            ],
            "origins": ax.plot([], [], "s", color="0.4", ms=3, alpha=alpha, **kw)[0],
            "real": ax.plot(
                [],
                [],
                "-",
                color="C0",
                lw=3,
                alpha=alpha,
                solid_capstyle="round",
                label="real" if labels else None,
                **kw,
            )[0],
            "virtual": ax.plot(
                [],
                [],
                "--",
                color="C1",
                lw=1.5,
                alpha=alpha,
                label="virtual" if labels else None,
                **kw,
            )[0],
            "target": ax.plot(
                [], [], "x", color="k", ms=6, mew=1.5, label="desired tip" if labels else None, **kw
            )[0],
        }
    for k, line in enumerate(artists["tendons"]):
        line.set_data(*_proj(m, paths[k]))
        line.set_linewidth(0.5 + (1.5 if forces is not None else 0.5) * shade[k])
        line.set_alpha(alpha * (0.45 + 0.55 * shade[k] if forces is not None else 1.0))
    artists["origins"].set_data(*_proj(m, origins))
    artists["real"].set_data(*_chain(m, base, tip))
    if virtual_tip is not None:
        vb = base if virtual_base is None else virtual_base
        artists["virtual"].set_data(*_chain(m, vb, virtual_tip))
    artists["target"].set_data(*(_proj(m, target)[:, None] if target is not None else ([], [])))
    return artists


def _chain(m, base, tip):
    """Projected polyline through every segment base -> tip, NaN between segments."""
    base, tip = np.atleast_2d(base), np.atleast_2d(tip)
    gap = np.full_like(base, np.nan)
    return _proj(m, np.stack([base, tip, gap], axis=1).reshape(-1, 3)[:-1])


def _pose(traj, i):
    """draw_posture's arrays for save index i of a trajectory."""
    return dict(
        base=2 * traj.real_com[i] - traj.real_segment_tip[i],
        tip=traj.real_segment_tip[i],
        origins=traj.path[i][:, 0],
        insertions=traj.insertion[i],
        paths=traj.path[i],
        virtual_base=2 * traj.virtual_com[i] - traj.virtual_segment_tip[i],
        virtual_tip=traj.virtual_segment_tip[i],
    )


def _length(traj) -> float:
    """The chain's length at rest [m]."""
    return (
        float(2 * np.linalg.norm(traj.real_segment_tip[0] - traj.real_com[0], axis=-1).sum())
        or 0.04
    )


def _target(traj):
    """The path the figures show as desired: the desired tip, or (joint paths) the
    virtual tip."""
    return traj.virtual_tip if traj.desired_tip is None else traj.desired_tip


def _pose_indices(traj, n: int) -> np.ndarray:
    """n save indices spread evenly along the desired tip's path (by arc length), so
    that the poses of a motion that dwells (flexion: rest, hold, rest) do not pile up."""
    tip = np.asarray(_target(traj))
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(tip, axis=0), axis=1))])
    if s[-1] <= 1e-12:
        return np.linspace(0, len(tip) - 1, n).astype(int)
    return np.unique(np.searchsorted(s, np.linspace(0, s[-1], n)).clip(0, len(tip) - 1))


def postures(traj, path: Path, kind: str, n_poses: int = 7) -> None:
    """Figs. 7 / 13 / 18: postures of both phalanges in 3-D, with the tendons (poses evenly
    spaced along the desired tip path, later ones darker), and the tip paths in the plane
    of the motion."""
    idx = _pose_indices(traj, n_poses)
    fig = _figure((12, 4.6), adjust=dict(left=0.0, right=0.98, bottom=0.1, top=0.92, wspace=0.1))
    grid = fig.add_gridspec(1, 2, width_ratios=(1.25, 1))
    ax = fig.add_subplot(grid[0])
    posture_axes(ax, "oblique", _length(traj))
    for j, i in enumerate(idx):
        a = draw_posture(
            ax,
            **_pose(traj, i),
            alpha=0.3 + 0.7 * j / max(len(idx) - 1, 1),
            labels=j == len(idx) - 1,
        )
    ax.plot(
        *_proj(VIEWS["oblique"], _target(traj)),
        ":",
        color="k",
        lw=1,
        label="desired tip path" if traj.desired_tip is not None else "virtual tip path",
    )
    x0, x1 = ax.get_xlim()
    ax.set_xlim(x0 - 0.3 * (x1 - x0), x1)  # room for the legend, left of the box
    ax.legend(
        handles=[a["real"], a["virtual"], ax.lines[-1], *a["tendons"]],
        loc="upper left",
        fontsize=8,
        frameon=False,
    )
    ax.set_title(
        f"Postures at {len(idx)} points of the path: real (solid), virtual (dashed), tendons",
        fontsize=11,
    )
    (i, j), view = _PLANES.get(kind, ((0, 2), "distal"))
    ax2 = fig.add_subplot(grid[1])
    for name, style in (("virtual_tip", "--"), ("real_tip", "-"), ("desired_tip", ":")):
        if getattr(traj, name) is None:
            continue
        p = getattr(traj, name) * MM
        ax2.plot(p[:, i], p[:, j], style, label=name.replace("_", " "))
    ax2.set(
        xlabel=f"{'XYZ'[i]}0 [mm]",
        ylabel=f"{'XYZ'[j]}0 [mm]",
        aspect="equal",
        title=f"Tip paths, {view} view",
    )
    ax2.legend(fontsize=8, loc="best")
    ax2.grid(alpha=0.3)
    _save(fig, path)


def com(traj, path: Path) -> None:
    """Figs. 8 / 14 / 19: COM of the virtual and the real phalange (of a chain: every
    segment's, in turn)."""
    fig, axes = _figure(
        (7, 6),
        3,
        sharex=True,
        adjust=dict(left=0.12, right=0.97, bottom=0.09, top=0.94, hspace=0.22),
    )
    n_seg = traj.real_com.shape[1]
    for k, ax in enumerate(axes):
        for s in range(n_seg):
            tag = "" if n_seg == 1 else f", segment {s + 1}"
            ax.plot(
                traj.t, traj.virtual_com[:, s, k] * MM, "--", color=f"C{s}", label=f"virtual{tag}"
            )
            ax.plot(
                traj.t, traj.real_com[:, s, k] * MM, "-", lw=1, color=f"C{s}", label=f"real{tag}"
            )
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


_GRID_ADJUST = dict(left=0.08, right=0.98, bottom=0.08, top=0.91, wspace=0.24, hspace=0.2)


def _mtu_columns(traj, path: Path, rows, size, adjust, title: str) -> None:
    """One row per quantity, the MTUs split over two columns."""
    fig, axes = _figure(size, len(rows), 2, sharex=True, adjust=adjust)
    for col, mtus in enumerate(_split(traj.q_se.shape[1])):
        _per_mtu(axes[:, col], traj.t, rows, mtus)
        axes[-1, col].set_xlabel("t [s]")
    fig.suptitle(title)
    _save(fig, path)


def mtc_se(traj, path: Path) -> None:
    """Figs. 9 / 15 / 20: MTC forces, SE extensions and SE forces (MTUs in two columns)."""
    rows = [(traj.f_cf, "F_CF [N]"), (traj.q_se * 1e6, "q_SE [um]"), (traj.f_se, "F_SE [N]")]
    _mtu_columns(
        traj,
        path,
        rows,
        (11, 7.5),
        _GRID_ADJUST,
        "MTC forces, SE extensions, SE forces on the phalange",
    )


def pe(traj, path: Path) -> None:
    """Figs. 10 / 16 / 21: PE extensions and PE forces."""
    rows = [(traj.q_pe * MM, "q_PE [mm]"), (traj.f_pe, "F_PE [N]")]
    _mtu_columns(
        traj,
        path,
        rows,
        (11, 5.5),
        dict(_GRID_ADJUST, bottom=0.1, top=0.89),
        "PE extensions and forces",
    )


def energy(traj, path: Path) -> None:
    """Energy accounts: work in, stored, dissipated, and the balance residual."""
    e = traj.energy
    tot = lambda d: sum(v.reshape(len(traj.t), -1).sum(1) for v in d.values())  # noqa: E731
    stored = tot(e.stored)
    fig, axes = _figure(
        (7, 5.5),
        2,
        sharex=True,
        adjust=dict(left=0.13, right=0.97, bottom=0.1, top=0.93, hspace=0.2),
    )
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


def animation_frames(
    traj, frames: int = 60, kind: str | None = None, size=(800, 400), dpi: int = 100
) -> list[np.ndarray]:
    """RGB frames (h, w, 3 uint8) of both phalanges and the tendons over the run: the
    oblique 3-D view and the plane of the motion (`kind`, as in `postures`), on fixed
    axes; only the moving artists are redrawn per frame (blitting on an Agg canvas)."""
    traj = _np(traj)
    idx = np.linspace(0, len(traj.t) - 1, frames).round().astype(int)
    fig = _figure(
        (size[0] / dpi, size[1] / dpi),
        dpi=dpi,
        adjust=dict(left=0.0, right=0.99, bottom=0.1, top=0.86, wspace=0.1),
    )
    length = _length(traj)
    plane = _PLANES.get(kind, ((0, 2), "distal"))[1]
    f_scale = float(np.max(np.abs(traj.f_se))) or 1.0
    panels = []
    for col, view in enumerate(("oblique", plane)):
        ax = fig.add_subplot(1, 2, col + 1)
        posture_axes(ax, view, length, fontsize=6)
        ax.plot(*_proj(view_matrix(view), _target(traj)), ":", color="0.5", lw=0.8)
        panels.append((ax, view))
    panels[1][0].set_title(f"{plane} view", fontsize=8)
    fig.suptitle(
        "Phalange: real (solid), virtual (dashed); tendons H_i -> P_i, width ~ SE force",
        fontsize=8,
        x=0.01,
        y=0.985,
        ha="left",
    )
    step = (traj.t[-1] - traj.t[0]) / max(frames - 1, 1)  # enough digits to tell frames apart
    digits = int(np.clip(np.ceil(-np.log10(step)), 1, 6)) if step > 0 else 1
    clock = fig.text(0.98, 0.98, "", fontsize=9, ha="right", va="top", animated=True)
    art = [
        draw_posture(ax, **_pose(traj, idx[0]), view=view, animated=True, labels=c == 0)
        for c, (ax, view) in enumerate(panels)
    ]
    fig.legend(
        handles=[art[0]["real"], art[0]["virtual"], art[0]["target"], *art[0]["tendons"]],
        loc="upper left",
        bbox_to_anchor=(0.01, 0.955),
        ncol=3 + len(art[0]["tendons"]),
        fontsize=6.5,
        frameon=False,
        handlelength=1.8,
        columnspacing=1.2,
    )
    canvas = fig.canvas
    canvas.draw()
    background = canvas.copy_from_bbox(fig.bbox)
    out = []
    for i in idx:
        canvas.restore_region(background)
        for (ax, view), a in zip(panels, art):
            draw_posture(
                ax,
                **_pose(traj, i),
                forces=traj.f_se[i],
                f_scale=f_scale,
                target=_target(traj)[i],
                view=view,
                artists=a,
            )
            for artist in (*a["tendons"], a["origins"], a["real"], a["virtual"], a["target"]):
                ax.draw_artist(artist)
        clock.set_text(f"t = {traj.t[i]:5.{digits}f} s")
        fig.draw_artist(clock)
        out.append(np.asarray(canvas.buffer_rgba())[..., :3].copy())
    return out


def write_gif(frames, path: Path, fps: float = 12.0) -> None:
    """Write RGB frames as a looping GIF with Pillow: one adaptive palette (from the first,
    middle and last frames) shared by all frames, no dithering."""
    from PIL import Image

    sample = np.concatenate([frames[0], frames[len(frames) // 2], frames[-1]], axis=0)
    palette = Image.fromarray(sample).quantize(colors=255, method=Image.Quantize.MEDIANCUT)
    images = [
        Image.fromarray(f).quantize(palette=palette, dither=Image.Dither.NONE) for f in frames
    ]
    images[0].save(
        path,
        save_all=True,
        append_images=images[1:],
        duration=round(1000 / fps),
        loop=0,
        optimize=False,
    )


def animation(traj, path: Path, frames: int = 60, kind: str | None = None) -> None:
    """GIF of both phalanges and the tendons over the run (12 frames per second)."""
    write_gif(animation_frames(traj, frames, kind), path)


def loss_curve(losses, path: Path, label: str) -> None:
    """Objective against optimisation step."""
    fig, ax = _figure((6, 3.5), 1)
    ax.plot(np.arange(len(losses)), losses, "o-", ms=3)
    ax.set(xlabel="step", ylabel="objective", title=label)
    if (losses > 0).all():
        ax.set_yscale("log")
    ax.grid(alpha=0.3, which="both")
    _save(fig, path, tight=True)


def tip_paths(before, after, path: Path, kind: str, commanded: bool = False) -> None:
    """The desired tip path (joint paths: the virtual tip's before tuning) against the
    real tip before and after tuning, in the plane of motion; with `commanded` (tuned
    command offsets) also the commanded tip, or on joint paths the virtual tip driven
    along the commanded joint paths."""
    (i, j), view = _PLANES.get(kind, ((0, 2), "distal"))
    want = "desired path" if before.desired_tip is not None else "virtual tip path"
    target = _target(before)
    command = after.virtual_tip if after.command_tip is None else after.command_tip
    fig, ax = _figure((6, 5), 1)
    ax.plot(*(target[:, [i, j]] * MM).T, ":", color="k", label=want)
    ax.plot(*(before.real_tip[:, [i, j]] * MM).T, "-", label="real tip, nominal")
    ax.plot(*(after.real_tip[:, [i, j]] * MM).T, "-", label="real tip, optimised")
    if commanded:
        ax.plot(*(command[:, [i, j]] * MM).T, "--", lw=1, label="optimised command")
    rms = lambda tr: np.sqrt(np.mean(np.sum((tr.real_tip - target) ** 2, 1))) * MM  # noqa: E731
    ax.set(
        xlabel=f"{'XYZ'[i]}0 [mm]",
        ylabel=f"{'XYZ'[j]}0 [mm]",
        aspect="equal",
        title=f"Tip vs {want} ({view} view): RMS {rms(before):.3g} -> {rms(after):.3g} mm",
    )
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    _save(fig, path, tight=True)


def sensitivity_bars(rows, metrics, path: Path, values, top: int = 12) -> None:
    """Horizontal bars of d log metric / d log parameter, largest first, one panel per metric."""
    fig, axes = _figure((5 * len(metrics), 0.35 * top + 1.5), 1, len(metrics))
    for ax, m in zip(np.atleast_1d(axes), metrics):
        key = f"elasticity_{m}"
        best = sorted(rows, key=lambda r: -abs(r[key]))[:top][::-1]
        ax.barh(
            [r["parameter"] for r in best],
            [r[key] for r in best],
            color=["C3" if r[key] > 0 else "C0" for r in best],
        )
        ax.set(title=f"{m} = {values[m]:.3g}", xlabel="d log metric / d log parameter")
        ax.axvline(0, color="k", lw=0.5)
        ax.tick_params(axis="y", labelsize=7)
    fig.tight_layout()
    _save(fig, path, tight=True)


def sweep_figures(table, paths, out: Path, factorial: bool) -> list[str]:
    """Line plots of the metrics against one swept parameter, or heat maps over a
    two-parameter factorial grid (failed members blank, marked x). Returns file names."""
    from matplotlib.ticker import NullFormatter

    path_error = "tip_max_mm" if "tip_max_mm" in table else "angle_max_deg"  # joint paths
    metrics = ("tracking_rms_mm", path_error, "effort", "steps")
    ok = table["status"] == "ok"
    if len(paths) == 1 or (len(paths) == 2 and not factorial):
        x = table[paths[0]]
        order = np.argsort(x)
        fig, axes = _figure((6, 2.2 * len(metrics)), len(metrics), sharex=True)
        for ax, name in zip(axes, metrics):
            y = np.where(ok, table[name], np.nan)[order]
            ax.plot(x[order], y, "o-", ms=3)
            ax.plot(x[order][~ok[order]], np.zeros((~ok).sum()), "rx", label="failed")
            ax.set(ylabel=name)
            ax.grid(alpha=0.3)
        axes[-1].set(xlabel=paths[0])
        if _log_spaced(x):
            axes[-1].set_xscale("log")
        _save(fig, out / "sweep_lines.png", tight=True)
        return ["sweep_lines.png"]
    if len(paths) != 2:
        return []  # three or more axes: the CSV holds everything, no figure fits
    xs, ys = np.unique(table[paths[0]]), np.unique(table[paths[1]])
    ix = np.searchsorted(xs, table[paths[0]])
    iy = np.searchsorted(ys, table[paths[1]])
    fig, axes = _figure((10, 8), 2, 2)
    for ax, name in zip(axes.ravel(), metrics):
        grid = np.full((ys.size, xs.size), np.nan)
        grid[iy[ok], ix[ok]] = table[name][ok]
        mesh = ax.pcolormesh(
            _edges(xs), _edges(ys), grid, shading="flat", cmap="viridis", norm=_norm(grid)
        )
        ax.plot(table[paths[0]][~ok], table[paths[1]][~ok], "rx", ms=6)
        fig.colorbar(mesh, ax=ax, label=name)
        ax.set(xlabel=paths[0], ylabel=paths[1], title=name)
        for axis, v in (("x", xs), ("y", ys)):
            if _log_spaced(v):
                getattr(ax, f"set_{axis}scale")("log")
                getattr(ax, f"{axis}axis").set_minor_formatter(NullFormatter())
    fig.tight_layout()
    _save(fig, out / "sweep_heatmap.png", tight=True)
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
        names["animation.gif"] = lambda p: animation(traj, p, kind=kind)
    for name in tqdm(names, desc="figures", disable=not progress, leave=False):
        names[name](out / name)
    return list(names)
