"""Pictures of an env state: the segments, the tendon paths (shaded by force) and the
desired tip.

Two orthographic views of {0}: the side (seen along Z0) and the front (seen along X0),
drawn with matplotlib on an Agg canvas for "rgb_array"; "human" shows the same
figure in a pyplot window.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxphal import plant as phys

from ._env import plant_physics


@functools.partial(jax.jit, static_argnums=0)
def _scene(env, state, params):
    """What a frame shows, in one compiled call [m]: each segment's base and tip, the
    tendon paths, the SE forces / F_max, the target and the episode's desired tip path
    (120 points)."""
    r = phys.readout(state.plant, plant_physics(state, params))
    want = env.desired_tip(state.task, state.t, params)
    ts = jnp.linspace(0.0, params.horizon, 120)
    path = jax.vmap(lambda t: env.desired_tip(state.task, t, params))(ts)
    return r.base, r.segment_tip, r.path, r.f_se / params.f_max, want, path


class Renderer:
    """Draws frames on one matplotlib figure built at the first frame: its axes are drawn
    once and kept as a background, each frame restores it and draws only the moving
    lines on it (blitting: a few ms a frame instead of ~45)."""

    def __init__(self, mode: str, size=(640, 320)):
        self.mode = mode
        self.size = size
        self._fig = None
        self._window = None

    def _build(self, env, params, n_mtu: int):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        w, h = self.size
        fig = Figure(figsize=(w / 80, h / 80), dpi=80)
        FigureCanvasAgg(fig)
        org = np.asarray(params.physics.mtu.origins) * 1e3
        ph = params.physics.phalange
        lim = 1.1 * float(np.linalg.norm(ph.rest_bases()[-1] + ph.tip[-1])) * 1e3
        views = (("side (along Z0)", 0, "X0 [mm]"), ("front (along X0)", 2, "Z0 [mm]"))
        self._lines = []
        for i, (title, axis, label) in enumerate(views):
            ax = fig.add_subplot(1, 2, i + 1)
            moving = {"animated": True}
            path = ax.plot([], [], color="0.75", lw=1, ls="--", label="desired path", **moving)[0]
            mtus = [ax.plot([], [], lw=1.5, **moving)[0] for _ in range(n_mtu)]
            bones = ax.plot(
                [], [], color="0.2", lw=8, solid_capstyle="round", label="segments", **moving
            )[0]
            ax.plot(org[:, axis], org[:, 1], "s", color="0.4", ms=4)
            want = ax.plot([], [], "*", color="C1", ms=12, label="target", **moving)[0]
            self._lines.append((axis, path, mtus, bones, want))
            ax.set_xlim(-lim, lim)
            ax.set_ylim(-0.15 * lim, lim)
            ax.set_aspect("equal")
            ax.set_title(title, fontsize=9)
            ax.set_xlabel(label, fontsize=8)
            ax.set_ylabel("Y0 [mm]", fontsize=8)
            ax.tick_params(labelsize=7)
        fig.axes[0].legend(fontsize=7, loc="lower left")
        self._title = fig.suptitle("", fontsize=9, animated=True)
        fig.tight_layout(rect=(0, 0, 1, 0.95))
        fig.canvas.draw()
        self._background = fig.canvas.copy_from_bbox(fig.bbox)
        self._fig = fig

    def draw(self, env, state, params):
        base, tip, tendon, force, want, path = (np.asarray(x) for x in _scene(env, state, params))
        base, tip, tendon, want, path = (x * 1e3 for x in (base, tip, tendon, want, path))  # mm
        if self._fig is None:
            self._build(env, params, len(force))
        # The segments as one line broken between them (NaN), base to tip each.
        gap = np.full_like(base, np.nan)
        bone = np.stack([base, tip, gap], axis=1).reshape(-1, 3)
        fig = self._fig
        fig.canvas.restore_region(self._background)
        for axis, path_line, mtus, bones, want_line in self._lines:
            path_line.set_data(path[:, axis], path[:, 1])
            for k, line in enumerate(mtus):
                shade = min(max(float(force[k]), 0.0), 1.0)
                line.set_data(tendon[k, :, axis], tendon[k, :, 1])
                line.set_color((0.9 * shade + 0.1, 0.2, 0.8 * (1 - shade)))
            bones.set_data(bone[:, axis], bone[:, 1])
            want_line.set_data([want[axis]], [want[1]])
            for line in (path_line, *mtus, bones, want_line):
                line.axes.draw_artist(line)
        self._title.set_text(f"{env.name}  t = {float(state.t):.2f} s")
        fig.draw_artist(self._title)
        image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
        if self.mode == "human":
            self._show(image)
            return None
        return image

    def _show(self, image):
        import matplotlib.pyplot as plt

        if self._window is None:
            plt.ion()
            fig, ax = plt.subplots(figsize=(self.size[0] / 80, self.size[1] / 80), dpi=80)
            ax.axis("off")
            self._window = (fig, ax.imshow(image))
        else:
            self._window[1].set_data(image)
        self._window[0].canvas.draw_idle()
        plt.pause(0.001)

    def close(self):
        if self._window is not None:
            import matplotlib.pyplot as plt

            plt.close(self._window[0])
            self._window = None
        self._fig = None
