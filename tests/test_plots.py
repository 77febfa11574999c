"""The run figure: one matplotlib figure reused for run after run draws each as a fresh one would."""

import numpy as np

from aerorl.plots import RunFigure, run_figure


def path(scale: float, steps: int = 60) -> np.ndarray:
    """A gliding path (x, y, u, v, beta) of ``steps`` control steps, ``scale`` chords long."""
    s = np.linspace(0.0, 1.0, steps)
    return np.column_stack([0.01 * scale * s, -0.003 * scale * s ** 2, np.ones(steps), np.zeros(steps), 0.3 * s])


def pixels(file) -> np.ndarray:
    import matplotlib.pyplot as plt

    return plt.imread(file)


def test_a_reused_figure_draws_the_second_run_as_a_fresh_figure_does(tmp_path):
    first = ([path(300), path(200)], [np.array([3.0, -0.9]), np.array([2.0, -0.6])], np.arange(40) * 90.0,
             np.linspace(-50, 110, 40), "td3 seed 1: LOST (test return -50.00)")
    second = ([path(100)], [np.array([1.0, -0.3])], np.arange(5) * 60.0, np.linspace(80, 109, 5),
              "td3 seed 2: WON (test return 109.00)")
    with RunFigure() as figure:
        figure.save(tmp_path / "a.png", *first, chord=0.01, tolerance=0.0201, won=[False, True])
        figure.save(tmp_path / "b.png", *second, chord=0.01, tolerance=0.0201, won=[True])
    run_figure(tmp_path / "fresh.png", *second, chord=0.01, tolerance=0.0201, won=[True])
    b, fresh, a = pixels(tmp_path / "b.png"), pixels(tmp_path / "fresh.png"), pixels(tmp_path / "a.png")
    assert b.shape == fresh.shape == (495, 1320, 4)  # 12 x 4.5 inches at 110 dpi
    np.testing.assert_array_equal(b, fresh)
    assert np.abs(a - b).max() > 0.5  # the first run's figure differs (its legend, paths and curve)
