"""Figure helpers that must not fail on the data a sweep can produce."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from covg_jax.sim.plots import histogram  # noqa: E402


def test_histogram_of_values_equal_to_float32_round_off_has_one_bin():
    # the hardware passage's repetitions share one clearance to float32 round-off; numpy's own
    # 30 bins over that range raise "Too many bins for data range"
    clr = np.float32(0.3217) + np.arange(16, dtype=np.float32) * np.float32(3e-8)
    fig, ax = plt.subplots()
    histogram(ax, clr)
    counts = [p.get_height() for p in ax.patches]
    plt.close(fig)
    assert counts == [16.0]


def test_histogram_drops_non_finite_values_and_bins_the_rest():
    x = np.array([0.1, 0.2, np.inf, np.nan, 0.3, 0.4])
    fig, ax = plt.subplots()
    histogram(ax, x, bins=4)
    counts = [p.get_height() for p in ax.patches]
    plt.close(fig)
    assert sum(counts) == 4 and len(counts) == 4
    fig, ax = plt.subplots()
    histogram(ax, np.array([np.nan, np.inf]))  # nothing finite: a note, no error
    assert ax.texts and not ax.patches
    plt.close(fig)
