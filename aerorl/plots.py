"""Figures: trajectories with A and B, evaluation-return curves, environment frames."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _plate_segment(x, y, beta, chord):
    # beta is measured counter-clockwise from the -x axis; the plate spans one chord about (x, y).
    dx, dy = -np.cos(beta) * chord / 2, -np.sin(beta) * chord / 2
    return [x - dx, x + dx], [y - dy, y + dy]


PLATE_GLYPH = 0.3  # plate outlines are drawn at this fraction of the chord, so that the path stays visible


def plot_trajectory(ax, path, target, chord=0.01, label=None, color=None, tolerance=None, plates=6,
                    target_label="B", target_color="r"):
    """Draw a path (array (T, 5): x, y, u, v, beta) in chords, with A, B and a few plate outlines
    (at 0.3 of the chord, pitch angle to scale). ``target_label``, ``target_color``: B's name and
    colour (``None``: the path's colour)."""
    path = np.asarray(path)
    x, y = path[:, 0] / chord, path[:, 1] / chord
    (line,) = ax.plot(x, y, label=label, color=color, lw=1.5)
    for i in np.linspace(0, len(path) - 1, plates).astype(int):
        px, py = _plate_segment(path[i, 0], path[i, 1], path[i, 4], PLATE_GLYPH * chord)
        ax.plot(np.array(px) / chord, np.array(py) / chord, color=line.get_color(), lw=2, alpha=0.7)
    ax.plot(0, 0, "ko")
    ax.annotate("A", (0, 0), textcoords="offset points", xytext=(4, 4))
    tx, ty = np.asarray(target) / chord
    tc = line.get_color() if target_color is None else target_color
    ax.plot(tx, ty, "*", color=tc, ms=12)
    ax.annotate(target_label, (tx, ty), textcoords="offset points", xytext=(4, 4), color=tc)
    if tolerance is not None:
        ax.add_patch(plt.Circle((tx, ty), tolerance / chord, color=tc, fill=False, lw=0.8))
    ax.set_xlabel("x / c")
    ax.set_ylabel("y / c")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    return line


class RunFigure:
    """The figure of a run: test trajectories beside the evaluation-return curve, as a PNG.

    One matplotlib figure draws run after run (:meth:`save`), at fixed margins that hold the labels
    of any run: an ensemble writes a figure per member, and making a figure and fitting its layout
    cost more than drawing it. A context manager; :meth:`close` releases the figure."""

    MARGINS = {"left": 0.07, "right": 0.985, "bottom": 0.13, "top": 0.85, "wspace": 0.19}

    def __init__(self):
        self.fig, (self.ax1, self.ax2) = plt.subplots(1, 2, figsize=(12, 4.5))
        self.fig.subplots_adjust(**self.MARGINS)

    def save(self, path_file, paths, targets, eval_steps, eval_returns, title, chord=0.01, tolerance=None, won=None):
        """Draw one run (paths: arrays (T, 5) to their ``targets``; ``won``: each path's outcome) and save it."""
        ax1, ax2 = self.ax1, self.ax2
        ax1.cla()
        ax2.cla()
        several = len(paths) > 1  # Task 2: path i and its target B_i share a colour and a number
        colors = plt.get_cmap("tab10")
        for i, (p, t) in enumerate(zip(paths, targets)):
            outcome = None if won is None else ("won" if won[i] else "lost")
            if several:
                plot_trajectory(ax1, p, t, chord, tolerance=tolerance, color=colors(i % 10), target_color=None,
                                target_label=f"B{i + 1}", label=f"to B{i + 1}" + (f": {outcome}" if outcome else ""))
            else:
                plot_trajectory(ax1, p, t, chord, tolerance=tolerance, label=outcome)
        ax1.set_title("test trajectory" if not several else f"test trajectories ({len(paths)} targets; path to B_i in B_i's colour)")
        if (won is not None or several) and len(paths) <= 12:
            ax1.legend(fontsize=8)
        if len(eval_returns):
            ax2.plot(eval_steps, eval_returns, lw=1)
        ax2.set_xlabel("control steps (environment samples)")
        ax2.set_ylabel("evaluation return")
        ax2.grid(alpha=0.3)
        ax2.set_title("evaluation after each training episode")
        self.fig.suptitle(title)
        self.fig.savefig(path_file, dpi=110)

    def close(self) -> None:
        plt.close(self.fig)

    def __enter__(self) -> "RunFigure":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def run_figure(path_file, paths, targets, eval_steps, eval_returns, title, chord=0.01, tolerance=None, won=None):
    """One run's :class:`RunFigure`, saved to ``path_file``."""
    with RunFigure() as figure:
        figure.save(path_file, paths, targets, eval_steps, eval_returns, title, chord, tolerance, won)


def render_frame(path, target, chord, beta, size=(480, 320)) -> np.ndarray:
    """An RGB frame (H, W, 3) of the plate's path so far, for ``render_mode='rgb_array'``."""
    fig, ax = plt.subplots(figsize=(size[0] / 80, size[1] / 80), dpi=80)
    plot_trajectory(ax, path, target, chord, plates=2)
    fig.tight_layout()
    fig.canvas.draw()
    frame = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return frame


def training_figure(path_file, episodes, targets, train_returns, eval_returns, test_path, test_actions, test_target,
                    test_return, title, chord=0.01):
    """One run's training, as the paper's Figures 8 and 9 draw it. Top: the evaluation return after
    each episode (8a) and every trajectory explored in training (8b), coloured by episode. Bottom:
    the first and the best training episode (highest training return) and the test episode, their
    trajectories, normalised actions and pitch angles (9a-c). ``episodes``: one array (rows, 6:
    x, y, u, v, beta, action) per training episode, as :class:`aerorl.trainer.TrainingRecorder`
    records them; ``targets``: each episode's B; ``train_returns`` and ``eval_returns``: one per episode."""
    from matplotlib.collections import LineCollection

    n = len(episodes)
    fig = plt.figure(figsize=(15, 8.5))
    gs = fig.add_gridspec(2, 3)
    ax_h, ax_p = fig.add_subplot(gs[0, 0]), fig.add_subplot(gs[0, 1:])
    cmap, norm = plt.get_cmap("viridis"), plt.Normalize(0, max(n - 1, 1))
    if len(eval_returns):
        sc = ax_h.scatter(np.arange(len(eval_returns)), eval_returns, c=np.arange(len(eval_returns)), cmap=cmap,
                          norm=norm, s=4)
        fig.colorbar(sc, ax=ax_h, label="episode")
    ax_h.set(xlabel="episode", ylabel="evaluation return", title="(8a) evaluation after each episode")
    ax_h.grid(alpha=0.3)
    lines = LineCollection([p[:, :2] / chord for p in episodes], cmap=cmap, norm=norm, lw=0.6, alpha=0.6)
    lines.set_array(np.arange(n))
    ax_p.add_collection(lines)
    tg = np.asarray(targets).reshape(-1, 2) / chord
    if len(np.unique(tg, axis=0)) > 1:  # Task 2: each episode's B
        ax_p.scatter(tg[:, 0], tg[:, 1], c=np.arange(len(tg)), cmap=cmap, norm=norm, s=6, marker="*")
    ax_p.plot(0, 0, "ko")
    ax_p.plot(*(np.asarray(test_target) / chord), "r*", ms=12)
    ax_p.autoscale()
    ax_p.set_aspect("equal", adjustable="datalim")
    ax_p.set(xlabel="x / c", ylabel="y / c", title=f"(8b) the {n} trajectories explored in training")
    ax_p.grid(alpha=0.3)
    ax_t, ax_a, ax_b = (fig.add_subplot(gs[1, i]) for i in range(3))
    shown = []
    if n:  # train_returns: one per recorded episode (eval.csv's train_return)
        best = int(np.argmax(train_returns[:n]))
        shown = [(episodes[0], tg[0] * chord, f"first episode (return {train_returns[0]:.2f})"),
                 (episodes[best], tg[best] * chord, f"best, episode {best} (return {train_returns[best]:.2f})")]
    test = np.column_stack([np.asarray(test_path), np.append(np.asarray(test_actions, dtype=float), np.nan)])
    shown.append((test, np.asarray(test_target), f"test (return {test_return:.2f})"))
    for (p, target, label), color in zip(shown, ("tab:gray", "tab:blue", "tab:red")):
        plot_trajectory(ax_t, p[:, :5], target, chord, label=label, color=color, plates=4)
        ax_a.plot(np.arange(len(p) - 1), p[:-1, 5], color=color, lw=1)
        ax_b.plot(np.arange(len(p)), np.degrees(p[:, 4]), color=color, lw=1)
    ax_t.legend(fontsize=8)
    ax_t.set_title("(9a) trajectories")
    ax_a.set(xlabel="control step", ylabel="normalised pitch rate", ylim=(-1.05, 1.05), title="(9b) actions")
    ax_b.set(xlabel="control step", ylabel="beta [deg]", title="(9c) pitch angle")
    for ax in (ax_a, ax_b):
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path_file, dpi=110)
    plt.close(fig)
