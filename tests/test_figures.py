"""The case figures on a synthetic flexion (no solve): every file written, the GIF's
frames move, draw_posture draws and updates one posture, and the import stays light."""

from __future__ import annotations

import subprocess
import sys
from typing import NamedTuple

import numpy as np
from PIL import Image

from conftest import FIGURE_FILES
from jaxphal import _figures as F


class _Energy(NamedTuple):
    stored: dict
    dissipated: dict
    input: dict
    residual: np.ndarray


class _Traj(NamedTuple):  # the fields of jaxphal's Trajectory that the figures read
    t: np.ndarray
    desired_angle: np.ndarray
    desired_tip: np.ndarray
    command_tip: np.ndarray
    real_com: np.ndarray
    virtual_com: np.ndarray
    real_tip: np.ndarray
    virtual_tip: np.ndarray
    real_segment_tip: np.ndarray  # (t, segments, 3)
    virtual_segment_tip: np.ndarray
    insertion: np.ndarray
    path: np.ndarray  # (t, n, points, 3)
    origins: np.ndarray
    q_se: np.ndarray
    q_pe: np.ndarray
    f_se: np.ndarray
    f_pe: np.ndarray
    f_cf: np.ndarray
    energy: _Energy | None


def _flexion(n=121, t_end=2.0, length=0.04):
    """Rotation about Z0 from 0 to 30 deg and back; virtual phalange 1 deg ahead."""
    t = np.linspace(0.0, t_end, n)
    theta = np.radians(30.0) * np.sin(np.pi * t / t_end) ** 2

    def rot(a):
        c, s, z, o = np.cos(a), np.sin(a), np.zeros_like(a), np.ones_like(a)
        return np.stack(
            [np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2
        )

    up = np.array([0.0, length, 0.0])
    tip, vtip = rot(theta) @ up, rot(theta + np.radians(1.0)) @ up
    signs = np.array([[-1, -1], [-1, 1], [1, -1], [1, 1]]) / np.sqrt(2)
    body = np.stack([0.005 * signs[:, 0], np.full(4, 0.01), 0.005 * signs[:, 1]], -1)
    origins = np.stack([0.02 * signs[:, 0], np.zeros(4), 0.02 * signs[:, 1]], -1)
    insertion = np.einsum("tij,kj->tki", rot(theta), body)
    f = 0.005 + 0.002 * np.outer(np.sin(theta), [1, 1, -1, -1])
    e = np.cumsum(f.sum(1)) * 1e-4
    energy = _Energy({"se": 0.5 * e}, {"de": 0.5 * e}, {"mtc": e}, 1e-9 * np.sin(t))
    path = np.stack([np.broadcast_to(origins, insertion.shape), insertion], axis=2)
    return _Traj(
        t,
        theta,
        tip,
        tip,
        tip[:, None] / 2,
        vtip[:, None] / 2,
        tip,
        vtip,
        tip[:, None],
        vtip[:, None],
        insertion,
        path,
        origins,
        f / 1.6e5,
        f / 1e3,
        f,
        0.1 * f,
        f,
        energy,
    )


def test_write_all_writes_every_file_and_a_moving_gif(tmp_path):
    traj = _flexion()
    names = F.write_all(traj, tmp_path, "flexion", gif=True)
    assert names == FIGURE_FILES
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(names)
    for name in names[:-1]:
        with Image.open(tmp_path / name) as im:
            assert im.format == "PNG" and min(im.size) > 300
    with Image.open(tmp_path / "animation.gif") as gif:
        assert gif.size == (800, 400) and gif.n_frames == 60 and gif.info["loop"] == 0
        assert 70 <= gif.info["duration"] <= 90  # ~12 frames per second
        frames = []
        for i in (0, 1, 30):
            gif.seek(i)
            frames.append(np.asarray(gif.convert("RGB"), dtype=int))
    moved = np.abs(frames[2] - frames[0]).sum(-1) > 60
    assert moved.mean() > 0.005  # the phalange swung: many pixels changed by t = 1 s
    still = np.abs(frames[1] - frames[0]).sum(-1) > 60
    assert still.mean() < moved.mean()  # and the first frames hardly differ
    assert (
        F.write_all(traj._replace(energy=None), tmp_path / "b", "adduction", gif=False) == names[:5]
    )


def test_draw_posture_draws_and_moves_one_posture():
    from matplotlib.figure import Figure

    traj = _flexion()
    ax = Figure().subplots()
    F.posture_axes(ax, "radial")
    pose = F._pose(traj, 0)
    art = F.draw_posture(
        ax,
        **pose,
        forces=[1.0, 2.0, 3.0, 4.0],
        f_scale=4.0,
        view="radial",
        target=traj.desired_tip[0],
    )
    n_lines = len(ax.lines)
    x, y = art["real"].get_data()
    np.testing.assert_allclose([x, y], [[0, 0], [0, 40]], atol=1e-9)  # base -> tip [mm]
    widths = [line.get_linewidth() for line in art["tendons"]]
    assert widths == sorted(widths) and widths[0] < widths[-1]  # shaded by force
    again = F.draw_posture(ax, **F._pose(traj, 60), view="radial", artists=art)
    assert again is art and len(ax.lines) == n_lines  # moved, not redrawn
    x, y = art["real"].get_data()
    np.testing.assert_allclose(
        [x[1], y[1]], 40 * np.array([-np.sin(np.radians(30)), np.cos(np.radians(30))]), atol=1e-6
    )
    xs, ys = art["tendons"][2].get_data()  # MTU 3: origin H_3 -> insertion P_3 (X0, Y0)
    np.testing.assert_allclose([xs[0], ys[0]], 1e3 * traj.origins[2, :2])
    np.testing.assert_allclose([xs[1], ys[1]], 1e3 * traj.insertion[60, 2, :2])
    oblique = Figure().subplots()
    F.posture_axes(oblique, "oblique")
    F.draw_posture(oblique, **pose)  # default view: the fixed 3-D camera
    assert not oblique.axison and len(oblique.lines) > n_lines


def test_import_does_not_load_matplotlib():
    code = (
        "import sys, jaxphal; before = set(sys.modules); import jaxphal._figures; "
        "print(sorted(m for m in set(sys.modules) - before if m.startswith('matplotlib')))"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert r.stdout.strip() == "[]"
