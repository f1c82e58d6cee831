import numpy as np
import pytest

from labcore.data.calibration import noise_for_target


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


def test_families_build_their_behaviour_policies():
    from labcore.data.calibration import MIXTURE_STD, behaviour_spec
    from labcore.sim.policies import NoisyScriptedPolicy, UniformMixtureScriptedPolicy

    gaussian, mixture = behaviour_spec("gaussian", 0.3), behaviour_spec("mixture", 0.4)
    assert isinstance(gaussian.build("metaworld/door-open-v3"), NoisyScriptedPolicy) and gaussian.noise_std == 0.3
    built = mixture.build("metaworld/door-open-v3")
    assert isinstance(built, UniformMixtureScriptedPolicy) and built.epsilon == 0.4 and built.noise_std == MIXTURE_STD
    wrong = behaviour_spec("mislocate", 0.2).build("metaworld/door-open-v3")
    assert isinstance(wrong, UniformMixtureScriptedPolicy) and wrong.distractor == "mislocate" and wrong.epsilon == 0.2
    with pytest.raises(ValueError, match="family"):
        behaviour_spec("sticky", 0.1)


def test_committed_mixture_calibrations_cover_the_ppl_tasks():
    from labcore.sim.policies import LIFT_TASK
    from labcore.studies.policy_label import PPL_TASKS, behaviour_levels

    for task in PPL_TASKS + (LIFT_TASK,):
        levels = behaviour_levels(task)
        assert 0 < levels["0.5"] < levels["0.2"] < 1, f"{task}: the 20% policy needs more mistakes than the 50% one"
