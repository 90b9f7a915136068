"""benchmarks/encoder_probe.py: the ridge probe's standardisation."""

from __future__ import annotations

import numpy as np

from conftest import load_benchmark

encoder_probe = load_benchmark("encoder_probe")


def test_a_feature_all_but_dead_on_the_fitting_moments_does_not_ruin_the_probe():
    """y is read off one good input; a second input barely varies while fitting (std
    1e-6, below the policies' floor) and moves by the floor on the test moments.
    Standardised by its own std it would stand 1,000 stds out there and ruin the fit;
    floored as the policies floor their inputs, it stands 1 out."""
    rng = np.random.default_rng(0)
    good_fit, good_test = rng.normal(size=(200, 1)), rng.normal(size=(100, 1))
    y_fit = good_fit + 0.1 * rng.normal(size=(200, 1))
    y_test = good_test + 0.1 * rng.normal(size=(100, 1))
    dead_fit = 1e-6 * rng.normal(size=(200, 1))
    dead_test = np.full((100, 1), encoder_probe.STD_FLOOR)
    clean = encoder_probe.ridge_r2(good_fit, y_fit, good_test, y_test)
    with_dead = encoder_probe.ridge_r2(np.hstack([good_fit, dead_fit]), y_fit,
                                       np.hstack([good_test, dead_test]), y_test)
    assert clean > 0.95
    assert abs(with_dead - clean) < 0.05  # unfloored: R^2 -42


def test_quiet_features_counts_the_inputs_below_the_floor_and_how_far_they_go():
    x_fit = np.array([[0.0, 1.0, 5.0], [0.0, -1.0, 5.0], [0.0, 1.0, 5.0 + 1e-4]])
    x_test = np.array([[0.0, 9.0, 5.0], [0.2, 0.0, 5.0]])
    quiet = encoder_probe.quiet_features(x_fit, x_test)
    # columns 0 and 2 are quiet; column 0 reaches 0.2 / 1e-3 = 200 floored stds
    assert quiet["count"] == 2
    assert abs(quiet["max_test_stds"] - 200.0) < 0.1
    assert quiet["test_moments_beyond_10"] == 0.5
