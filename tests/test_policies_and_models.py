import numpy as np
import pytest
import torch
from scipy.stats import norm

from labcore.sim.models import GaussianMLPConfig, GaussianMLPPolicy, inference_forward, load_policy, reduce_steps, save_policy
from labcore.sim.policies import gaussian_log_density, sample_action, scripted_policy


def test_gaussian_log_density_against_scipy():
    rng = np.random.default_rng(0)
    a, m, s = rng.normal(size=(5, 4)), rng.normal(size=(5, 4)), rng.uniform(0.1, 2, size=(5, 4))
    np.testing.assert_allclose(gaussian_log_density(a, m, s), norm.logpdf(a, m, s).sum(-1), rtol=1e-12)


def test_deterministic_density_is_a_dirac():
    assert gaussian_log_density([1.0, 2.0], [1.0, 2.0], [0.0, 0.0]) == np.inf
    assert gaussian_log_density([1.0, 2.5], [1.0, 2.0], [0.0, 0.0]) == -np.inf
    with pytest.raises(ValueError):
        gaussian_log_density([1.0], [1.0], [-1.0])


def test_sample_action_records_the_unclipped_sample():
    policy = scripted_policy("dmc/point_mass-easy", 0.7)
    obs = np.array([0.2, -0.1, 0.0, 0.0])
    step = sample_action(policy, obs, np.random.default_rng(1), -np.ones(2), np.ones(2))
    np.testing.assert_array_equal(step.executed, np.clip(step.sampled, -1, 1))
    assert step.log_prob == pytest.approx(norm.logpdf(step.sampled, step.mean, 0.7).sum())
    same = sample_action(policy, obs, np.random.default_rng(1), -np.ones(2), np.ones(2))
    np.testing.assert_array_equal(step.sampled, same.sampled)


def test_policy_log_prob_against_torch_distributions():
    torch.manual_seed(0)
    policy = GaussianMLPPolicy(GaussianMLPConfig(obs_dim=5, act_dim=3, hidden=(8, 8), init_log_std=-0.5))
    obs, act = torch.randn(2, 7, 5), torch.randn(2, 7, 3)
    expected = torch.distributions.Normal(policy.mean(obs), torch.exp(policy.log_std)).log_prob(act).sum(-1)
    logp = policy.log_prob(obs, act)
    assert logp.shape == (2, 7)
    torch.testing.assert_close(logp, expected)
    torch.testing.assert_close(reduce_steps(logp, "sum"), expected.sum(-1))
    mask = torch.ones(2, 7)
    mask[1, 4:] = 0
    torch.testing.assert_close(reduce_steps(logp, "mean", mask)[1], expected[1, :4].mean())
    with pytest.raises(ValueError, match="obs_dim"):
        policy.log_prob(torch.randn(2, 7, 4), act)
    with pytest.raises(ValueError, match="reduction"):
        reduce_steps(logp, "max")


def test_default_architecture_and_fixed_or_learned_std():
    fixed = GaussianMLPPolicy()
    sizes = [m.out_features for m in fixed.mean_net if isinstance(m, torch.nn.Linear)]
    assert sizes == [256, 256, 4] and fixed.mean_net[0].in_features == 39
    assert "log_std" not in dict(fixed.named_parameters())
    learned = GaussianMLPPolicy(GaussianMLPConfig(learn_log_std=True))
    assert "log_std" in dict(learned.named_parameters())


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(1)
    policy = GaussianMLPPolicy(GaussianMLPConfig(obs_dim=4, act_dim=2, hidden=(16,)))
    path = save_policy(policy, tmp_path / "p.pt", {"method": "test"})
    loaded = load_policy(path)
    obs = np.random.default_rng(0).normal(size=4)
    for x, y in zip(policy.action_distribution(obs), loaded.action_distribution(obs)):
        np.testing.assert_array_equal(x, y)
    blob = torch.load(path, weights_only=False)
    assert blob["labcore_version"] and blob["config"]["hidden"] == (16,) and blob["training"] == {"method": "test"}
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(Exception):
        load_policy(tmp_path / "junk.pt")
    with pytest.raises(FileNotFoundError):
        load_policy(tmp_path / "missing.pt")


class _RunsOnLoad:
    def __reduce__(self):
        import os

        return (os.system, ("touch RAN_ON_LOAD",))


def test_a_checkpoint_with_a_pickled_callable_is_refused_without_running_it(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    policy = GaussianMLPPolicy(GaussianMLPConfig(obs_dim=4, act_dim=2, hidden=(8,)))
    blob = {"format": "labcore.gaussian_mlp/1", "config": {}, "state_dict": policy.state_dict(), "training": _RunsOnLoad()}
    torch.save(blob, tmp_path / "crafted.pt")
    with pytest.raises(ValueError, match="not loaded"):
        load_policy(tmp_path / "crafted.pt")
    assert not (tmp_path / "RAN_ON_LOAD").exists()


def lift_obs(eef, cube, width=0.08, finger_speed=0.0):
    obs = np.zeros(42)
    obs[0:3], obs[32:35] = eef, cube
    obs[3:7] = [1.0, 0.0, 0.0, 0.0]  # gripper pointing down (x, y, z, w)
    obs[7:9] = [width / 2, -width / 2]
    obs[9:11] = [finger_speed, -finger_speed]
    return obs


def test_lift_controller_phases_by_hand():
    from labcore.sim.policies import LiftScripted

    policy = LiftScripted(noise_std=0.2)
    cube = np.array([0.0, 0.0, 0.82])
    cases = {  # gripper position, finger opening, finger speed -> phase
        "reach": (cube + [0.1, 0.0, 0.1], 0.08, 0.0),
        "descend": (cube + [0.002, 0.0, 0.05], 0.08, 0.0),
        "grasp": (cube + [0.0, 0.0, 0.003], 0.08, 0.0),
        "lift": (cube + [0.0, 0.0, 0.003], 0.042, 0.0),
    }
    for expected, (eef, width, speed) in cases.items():
        assert policy.phase(lift_obs(eef, cube, width, speed)) == expected
    assert policy.phase(lift_obs(cube, cube, 0.06, 0.3)) == "grasp"  # fingers still closing: wait
    mean, std = policy.action_distribution(lift_obs(*cases["reach"][:1], cube))
    assert mean[6] == -1.0 and np.all(std == 0.2) and mean.shape == (7,)
    np.testing.assert_allclose(mean[:3], [-1.0, 0.0, np.clip(10 * (0.06 - 0.1), -1, 1)])  # towards the hover point, clipped
    np.testing.assert_allclose(mean[3:6], 0.0, atol=1e-12)  # already pointing down: no rotation
    from scipy.spatial.transform import Rotation

    tilted = (Rotation.from_rotvec([0.1, 0.0, 0.0]) * Rotation.from_quat(LiftScripted.DOWN)).as_quat()
    np.testing.assert_allclose(policy.rotation_command(tilted), [-0.1, 0.0, 0.0], atol=1e-9)  # rot_gain 0.5 x (-0.1 rad) / 0.5 rad
    mean, _ = policy.action_distribution(lift_obs(cases["lift"][0], cube, 0.042))
    assert mean[6] == 1.0 and mean[2] == 1.0  # closed, going up to lift_to = 1.0 m
    # descending and grasping aim 1.5 cm below the cube's centre: just above the grasp zone the command is still 0.25 down
    mean, _ = policy.action_distribution(lift_obs(cube + [0.0, 0.0, 0.0101], cube, 0.08))
    assert policy.phase(lift_obs(cube + [0.0, 0.0, 0.0101], cube, 0.08)) == "descend"
    np.testing.assert_allclose(mean[[2, 6]], [10 * (-0.015 - 0.0101), -1.0])
    mean, _ = policy.action_distribution(lift_obs(*cases["grasp"][:1], cube, 0.08))
    np.testing.assert_allclose(mean[[2, 6]], [10 * (-0.015 - 0.003), 1.0])  # closing while still moving down
    with pytest.raises(ValueError, match="noise_std"):
        LiftScripted(-1.0)


def test_lift_controller_lifts_the_cube():
    from labcore.sim.envs import make_env

    env = make_env("robosuite/Lift", max_episode_steps=100)
    policy = scripted_policy("robosuite/Lift", 0.0)
    for seed in (0, 1):
        obs, _ = env.reset(seed=seed)
        lifted = False
        for _ in range(100):
            obs, _, _, truncated, info = env.step(policy.action_distribution(obs)[0])
            lifted |= info["success"]
        assert lifted, f"seed {seed}"


def test_inference_forward_gives_the_modules_bits():
    torch.manual_seed(3)
    policy = GaussianMLPPolicy(GaussianMLPConfig(obs_dim=39, act_dim=4, hidden=(256, 256), learn_log_std=True))
    for rows in (1, 5, 64):
        obs = np.random.default_rng(rows).standard_normal((rows, 39))
        with torch.no_grad():
            expected = policy.mean_net(torch.from_numpy(obs.astype(np.float32)))
            assert torch.equal(inference_forward(policy.mean_net, torch.from_numpy(obs.astype(np.float32))), expected)
        mean, std = policy.action_distribution(obs)
        assert mean.dtype == std.dtype == np.float64 and mean.shape == std.shape == (rows, 4)
        assert np.array_equal(mean, expected.numpy().astype(np.float64))
        assert np.array_equal(std, np.broadcast_to(torch.exp(policy.log_std).detach().numpy().astype(np.float64), (rows, 4)))
        std[0, 0] = -1.0  # the arrays are the caller's own
        assert policy.action_distribution(obs)[1][0, 0] > 0
