"""benchmarks/tilt_breakdown.py: the tilt bins and the per-block means, by hand."""

from __future__ import annotations


import numpy as np
import pytest

from conftest import load_benchmark

tilt_breakdown = load_benchmark("tilt_breakdown")


def test_block_means_average_each_block_of_50_over_seeds():
    # seed 0: 10 then 40 successes in its two blocks; seed 1: 20 then 0.
    seed_0 = np.r_[np.ones(10), np.zeros(40), np.ones(40), np.zeros(10)]
    seed_1 = np.r_[np.ones(20), np.zeros(30), np.zeros(50)]
    means = tilt_breakdown.block_means([seed_0, seed_1])
    assert means.tolist() == pytest.approx([(0.2 + 0.4) / 2, (0.8 + 0.0) / 2])


def test_block_means_refuse_a_partial_block():
    with pytest.raises(ValueError):
        tilt_breakdown.block_means([np.ones(75)])


def test_tilt_bins_split_at_their_lower_edges():
    tilts = np.array([0.0, 7.9, 8.0, 14.9, 15.0, 24.9])
    successes = np.array([1.0, 0.0, 1.0, 1.0, 0.0, 0.0])
    cells = tilt_breakdown.by_tilt(tilts, successes)
    assert cells == {"0-8 deg": (2, 0.5), "8-15 deg": (2, 1.0), "15-25 deg": (2, 0.0),
                     "all": (6, 0.5)}
