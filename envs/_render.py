"""Pictures of an env state: phalange, tendons (shaded by force) and the desired tip.

Two orthographic views of {0}: the side (seen along Z0) and the front (seen along X0),
drawn with matplotlib on an Agg canvas for "rgb_array"; "human" shows the same
figure in a pyplot window.
"""

from __future__ import annotations

import numpy as np

from jaxphal import plant as phys

from . import _tasks as tasks


class Renderer:
    def __init__(self, mode: str, size=(640, 320)):
        self.mode = mode
        self.size = size
        self._fig = None
        self._window = None

    def _figure(self):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        w, h = self.size
        fig = Figure(figsize=(w / 80, h / 80), dpi=80)
        FigureCanvasAgg(fig)
        return fig

    def draw(self, env, state, params):
        ph = params.physics
        r = phys.readout(state.plant, ph)
        base, tip = np.asarray(r.base)[0], np.asarray(r.tip)
        ins, org = np.asarray(r.insertion), np.asarray(ph.mtu.origins)
        force = np.asarray(r.f_se) / float(params.f_max)
        length = float(ph.phalange.length)
        want = np.asarray(tasks.desired(state.task, state.t, ph.phalange.length)[0])
        ts = np.linspace(0.0, float(params.horizon), 120)
        path = np.stack(
            [np.asarray(tasks.desired(state.task, t, ph.phalange.length)[0]) for t in ts]
        )
        if self._fig is None:
            self._fig = self._figure()
        fig = self._fig
        fig.clear()
        views = (("side (along Z0)", 0, "X0 [mm]"), ("front (along X0)", 2, "Z0 [mm]"))
        for i, (title, axis, label) in enumerate(views):
            ax = fig.add_subplot(1, 2, i + 1)
            mm = 1e3
            ax.plot(
                path[:, axis] * mm,
                path[:, 1] * mm,
                color="0.75",
                lw=1,
                ls="--",
                label="desired path",
            )
            for k in range(len(force)):
                shade = min(max(force[k], 0.0), 1.0)
                ax.plot(
                    [org[k, axis] * mm, ins[k, axis] * mm],
                    [org[k, 1] * mm, ins[k, 1] * mm],
                    color=(0.9 * shade + 0.1, 0.2, 0.8 * (1 - shade)),
                    lw=1.5,
                )
            ax.plot(
                [base[axis] * mm, tip[axis] * mm],
                [base[1] * mm, tip[1] * mm],
                color="0.2",
                lw=8,
                solid_capstyle="round",
                label="phalange",
            )
            ax.plot(org[:, axis] * mm, org[:, 1] * mm, "s", color="0.4", ms=4)
            ax.plot(want[axis] * mm, want[1] * mm, "*", color="C1", ms=12, label="target")
            lim = 1.1 * length * mm
            ax.set_xlim(-lim, lim)
            ax.set_ylim(-0.15 * lim, lim)
            ax.set_aspect("equal")
            ax.set_title(title, fontsize=9)
            ax.set_xlabel(label, fontsize=8)
            ax.set_ylabel("Y0 [mm]", fontsize=8)
            ax.tick_params(labelsize=7)
        fig.axes[0].legend(fontsize=7, loc="lower left")
        fig.suptitle(f"{env.name}  t = {float(state.t):.2f} s", fontsize=9)
        fig.tight_layout(rect=(0, 0, 1, 0.95))
        fig.canvas.draw()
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
