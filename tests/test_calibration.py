import numpy as np
import pytest

from labcore.calibration import noise_for_target


def test_interpolates_the_crossing():
    noise = np.array([0.1, 0.3, 0.5])
    rates = np.array([0.9, 0.6, 0.2])
    assert noise_for_target(noise, rates, 0.5) == pytest.approx(0.3 + 0.2 * (0.1 / 0.4))
    assert noise_for_target(noise, rates, 0.9) == pytest.approx(0.1)


def test_wiggles_are_flattened_to_a_monotone_curve():
    # 0.55 at noise 0.5 is sampling noise above 0.5 at noise 0.3: the running minimum keeps 0.5
    noise = np.array([0.1, 0.3, 0.5, 0.7])
    rates = np.array([0.9, 0.5, 0.55, 0.1])
    assert noise_for_target(noise, rates, 0.3) == pytest.approx(0.5 + 0.2 * (0.2 / 0.4))


def test_out_of_range_and_bad_grids():
    with pytest.raises(ValueError, match="outside"):
        noise_for_target(np.array([0.1, 0.2]), np.array([0.9, 0.8]), 0.5)
    with pytest.raises(ValueError, match="increasing"):
        noise_for_target(np.array([0.2, 0.1]), np.array([0.9, 0.8]), 0.85)
