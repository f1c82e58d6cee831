"""MuJoCo scenes in Rerun and Meshcat, checked against MuJoCo's own renderer and simulator."""

import base64
import re

import mujoco
import numpy as np
import pytest

from labcore.sim.envs import EnvSpec, make_env, make_env_from_spec, mujoco_handles, visual_geom_groups
from labcore.sim.replay import (ReplayMismatchError, log_rollout, record_comparison, record_pair, record_rollouts, resimulate,
                            rollout_with_poses)
from labcore.sim.rollouts import EpisodeJob, PolicySpec
from labcore.viz import rerun_scene as rs
from labcore.viz.meshcat_scene import Y_TO_Z, external_references, rollout_html
from labcore.viz.mujoco_geometry import body_names, geom_colour, quat_wxyz_to_xyzw, scene_parts, visual_geoms, visual_sites

ENVS = ["metaworld/bin-picking-v3", "metaworld/peg-insert-side-v3", "dmc/point_mass-easy", "robosuite/Lift"]


def renderer_objects(model, data, groups=(0, 1, 2), objtype=mujoco.mjtObj.mjOBJ_GEOM):
    """(object id -> rgba) of the geoms (or sites) MuJoCo's renderer puts in a scene with ``groups`` shown (default
    options otherwise), less those it draws fully transparent (Robosuite parks its marker sites at alpha -1)."""
    scene = mujoco.MjvScene(model, maxgeom=10_000)
    option = mujoco.MjvOption()
    shown = [1 if g in groups else 0 for g in range(len(option.geomgroup))]
    option.geomgroup[:] = shown
    option.sitegroup[:] = shown
    mujoco.mjv_updateScene(model, data, option, mujoco.MjvPerturb(), mujoco.MjvCamera(), mujoco.mjtCatBit.mjCAT_ALL, scene)
    return {g.objid: np.array(g.rgba) for g in scene.geoms[:scene.ngeom] if g.objtype == objtype and g.rgba[3] > 0}


def renderer_geoms(model, data, groups=(0, 1, 2)):
    return renderer_objects(model, data, groups, mujoco.mjtObj.mjOBJ_GEOM)


def renderer_sites(model, data, groups=(0, 1, 2)):
    return renderer_objects(model, data, groups, mujoco.mjtObj.mjOBJ_SITE)


def test_sites_follow_the_renderer_on_a_hand_made_model():
    xml = """<mujoco><asset><material name="blue" rgba="0 0 1 1"/></asset><worldbody>
      <site name="target" type="sphere" size=".03" rgba="1 0 0 1" pos=".5 0 0"/>
      <site name="hidden_group" type="sphere" size=".03" group="4" pos="1 0 0"/>
      <site name="transparent" type="box" size=".1 .1 .1" rgba="0 1 0 0"/>
      <body name="arm" pos="0 0 1"><geom type="box" size=".1 .1 .1"/>
        <site name="tip" type="box" size=".01 .02 .03" material="blue" pos="0 0 .2"/></body>
    </worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    reference = renderer_sites(model, data)
    sites = visual_sites(model)
    assert [s.name for s in sites] == ["site_target", "site_tip"] and sorted(reference) == [s.geom_id for s in sites]
    for site in sites:
        np.testing.assert_allclose(site.rgba, reference[site.geom_id], atol=1e-6)
    tip = sites[1]
    assert tip.kind == "box" and tip.body_id == 1 and tip.pos.tolist() == [0, 0, 0.2] and tip.size.tolist() == pytest.approx([0.01, 0.02, 0.03])
    assert [s.name for s in visual_sites(model, groups=(4,))] == ["site_hidden_group"]
    assert [p.name for p in scene_parts(model)][-2:] == ["site_target", "site_tip"]  # geoms, then sites


@pytest.mark.parametrize("env_id", ENVS + ["metaworld/reach-v3"])
def test_visual_sites_are_the_renderers(env_id):
    env = make_env(env_id)
    env.reset(seed=0)
    model, data = mujoco_handles(env)
    groups = visual_geom_groups(env_id)
    reference = renderer_sites(model, data, groups)
    sites = visual_sites(model, groups)
    assert sorted(s.geom_id for s in sites) == sorted(reference)
    for site in sites:
        np.testing.assert_allclose(site.rgba, reference[site.geom_id], atol=1e-6)


def static_value(path, entity, column):
    """The first row of a static column of ``entity`` in a recording."""
    from rerun.chunk import RrdReader

    for chunk in RrdReader(str(path)).store().stream().to_chunks():
        if chunk.entity_path == "/" + entity.strip("/") and not chunk.timeline_names:
            batch = chunk.to_record_batch()
            if column in batch.schema.names:
                return batch.column(column).to_pylist()[0]
    raise KeyError(f"{entity} has no static {column}")


def test_reachs_target_is_drawn_where_the_episode_put_it(tmp_path):
    """Reach's target is a site moved at every reset: each recorded scene draws it at its own episode's goal."""
    path = tmp_path / "reach.rrd"
    rollouts = record_rollouts("metaworld/reach-v3", PolicySpec("scripted", 0.3), 2, path, max_episode_steps=5, progress=False)
    targets = []
    for i, rollout in enumerate(rollouts):
        env = make_env_from_spec(rollout.episode.job.env)
        env.reset(seed=rollout.episode.job.seed)
        target = np.asarray(env.unwrapped._target_pos)
        world = body_names(mujoco_handles(env)[0])[0]
        drawn = static_value(path, f"episode_{i}/bodies/{world}/site_goal", "Transform3D:translation")
        np.testing.assert_allclose(np.array(drawn).ravel(), target, atol=1e-6)
        targets.append(target)
    assert np.linalg.norm(targets[0] - targets[1]) > 0.01  # two goals, two places: not one static marker


def test_colours_and_visibility_follow_the_renderer_on_a_hand_made_model():
    xml = """<mujoco><asset><material name="red" rgba="1 0 0 1"/></asset><worldbody>
      <geom name="material_only" type="box" size=".1 .1 .1" material="red"/>
      <geom name="rgba_beats_material" type="box" size=".1 .1 .1" material="red" rgba="0 1 0 1" pos="1 0 0"/>
      <geom name="transparent" type="sphere" size=".1" rgba="0 0 1 0" pos="2 0 0"/>
      <geom name="hidden_group" type="sphere" size=".1" group="3" pos="3 0 0"/>
      <geom name="capsule" type="capsule" fromto="0 0 0 0 0 1" size=".05"/>
    </worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    reference = renderer_geoms(model, data)
    assert [g.name for g in visual_geoms(model)] == ["material_only", "rgba_beats_material", "capsule"]
    assert sorted(reference) == [g.geom_id for g in visual_geoms(model)]
    for gid, rgba in reference.items():
        np.testing.assert_allclose(geom_colour(model, gid), rgba, atol=1e-6)
    np.testing.assert_allclose(geom_colour(model, 1), [0, 1, 0, 1])  # not the material's red
    assert [g.name for g in visual_geoms(model, groups=(3,))] == ["hidden_group"]  # a viewer showing group 3 only
    assert visual_geom_groups("robosuite/Lift") == (1, 2) and visual_geom_groups("metaworld/bin-picking-v3") == (0, 1, 2)


@pytest.mark.parametrize("env_id", ENVS)
def test_visual_geoms_are_the_renderers(env_id):
    env = make_env(env_id)
    env.reset(seed=0)
    model, data = mujoco_handles(env)
    groups = visual_geom_groups(env_id)
    reference = renderer_geoms(model, data, groups)
    geoms = visual_geoms(model, groups)
    assert sorted(g.geom_id for g in geoms) == sorted(reference)
    for g in geoms:
        np.testing.assert_allclose(g.rgba, reference[g.geom_id], atol=1e-6)
        if g.kind == "mesh":
            assert g.vertices.shape[1] == 3 and g.faces.max() < len(g.vertices)
            np.testing.assert_allclose(np.linalg.norm(g.normals, axis=1), 1.0, atol=1e-5)


@pytest.mark.parametrize("env_id", ENVS)
def test_recorded_scene_poses_and_series_match_the_simulator(env_id, tmp_path):
    path = tmp_path / "rollout.rrd"
    steps = 12
    (rollout,) = record_rollouts(env_id, PolicySpec("scripted", 0.3), 1, path, max_episode_steps=steps, progress=False)
    env = make_env_from_spec(rollout.episode.job.env)
    model, data = mujoco_handles(env)
    env.reset(seed=rollout.episode.job.seed)  # sites' colours and places are set at the reset (Robosuite hides its markers there)
    # one shape entity per visual geom and site of the model
    names = body_names(model)
    expected = sorted(f"/episode_0/bodies/{names[g.body_id]}/{g.name}" for g in scene_parts(model, visual_geom_groups(env_id)))
    assert rs.geometry_entities(path, "episode_0") == expected
    # body poses equal MjData at sampled steps of an independent run of the same job
    fresh = {}
    env.reset(seed=rollout.episode.job.seed)
    fresh[0] = (data.xpos.copy(), data.xquat.copy())
    for t, action in enumerate(rollout.episode.actions, start=1):
        env.step(action.astype(env.action_space.dtype))
        fresh[t] = (data.xpos.copy(), data.xquat.copy())
    for body in sorted({1, model.nbody // 2, model.nbody - 1}):
        columns = rs.read_columns(path, f"episode_0/bodies/{names[body]}")
        assert columns["step"] == list(range(steps + 1))
        for t in (0, 5, steps):
            np.testing.assert_allclose(np.array(columns["Transform3D:translation"][t]).ravel(), fresh[t][0][body], atol=1e-6)
            np.testing.assert_allclose(np.array(columns["Transform3D:quaternion"][t]).ravel(), quat_wxyz_to_xyzw(fresh[t][1][body]), atol=1e-6)
    # scalar series: one value per step, the episode's own numbers
    reward = rs.read_columns(path, "series/episode_0/reward")
    assert reward["step"] == list(range(1, steps + 1))
    np.testing.assert_allclose([v[0] for v in reward["Scalars:scalars"]], rollout.episode.rewards)
    for j in range(rollout.episode.actions.shape[1]):
        assert len(rs.read_columns(path, f"series/episode_0/action/{j}")["step"]) == steps
    logp = rs.read_columns(path, "series/episode_0/log_prob_behaviour")
    np.testing.assert_allclose([v[0] for v in logp["Scalars:scalars"]], rollout.episode.log_prob)
    sim_time = rs.read_columns(path, "episode_0/ee", timeline="sim_time")["sim_time"]
    assert np.all(np.diff(sim_time) > 0)


def test_shapes_are_converted_to_rerun_conventions(tmp_path):
    xml = """<mujoco><worldbody><body name="b" pos="0 0 1">
      <geom name="cap" type="capsule" size=".05 .2"/><geom name="cyl" type="cylinder" size=".1 .3"/>
      <geom name="ell" type="ellipsoid" size=".1 .2 .3"/><geom name="floor" type="plane" size="2 3 .1"/>
    </body></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    path = tmp_path / "shapes.rrd"
    with rs.recording_file(path, "shapes") as rec:
        rs.log_model(rec, model, "s")
    entities = rs.read_entities(path)
    from rerun.chunk import RrdReader

    values = {}
    for chunk in RrdReader(str(path)).store().stream().to_chunks():
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if ":" in name:
                values[(chunk.entity_path, name)] = batch.column(name).to_pylist()[0]
    assert values[("/s/bodies/b/cap", "Capsules3D:lengths")] == pytest.approx([0.4])  # MuJoCo's half-length 0.2
    assert np.array(values[("/s/bodies/b/cap", "Capsules3D:translations")]).ravel() == pytest.approx([0, 0, -0.2])  # centred
    assert values[("/s/bodies/b/cyl", "Cylinders3D:lengths")] == pytest.approx([0.6])
    assert np.array(values[("/s/bodies/b/ell", "Ellipsoids3D:half_sizes")]).ravel() == pytest.approx([0.1, 0.2, 0.3])
    assert np.abs(np.array(values[("/s/bodies/b/floor", "Mesh3D:vertex_positions")])).max(axis=0) == pytest.approx([2, 3, 0])
    assert "Mesh3D:vertex_positions" in entities["/s/bodies/b/floor"]
    # Meshcat's cylinders run along Y: the fix-up turns Y into Z
    np.testing.assert_allclose(Y_TO_Z[:3, :3] @ [0, 1, 0], [0, 0, 1], atol=1e-12)


def meshcat_commands(html):
    import umsgpack

    blobs = re.findall(r'fetch\("data:application/octet-binary;base64,([^"]+)"\)', html)
    return [umsgpack.unpackb(base64.b64decode(b)) for b in blobs]


@pytest.mark.parametrize("env_id", ["metaworld/bin-picking-v3", "dmc/point_mass-easy"])
def test_meshcat_page_holds_the_scene_and_is_offline(env_id):
    env = make_env(env_id, max_episode_steps=5)
    job = EpisodeJob(EnvSpec(env_id, max_episode_steps=5), seed=3)
    from labcore.sim.policies import scripted_policy

    rollout = rollout_with_poses(env, scripted_policy(env_id, 0.1), job)
    model, _ = mujoco_handles(env)
    html = rollout_html(model, rollout.trajectory)
    assert external_references(html) == []
    assert external_references('<script src="https://cdn.example.org/x.js"></script>')  # the check itself can fail
    commands = meshcat_commands(html)
    names = body_names(model)
    objects = {c["path"] for c in commands if c["type"] == "set_object"}
    for g in visual_geoms(model):
        assert f"/meshcat/scene/bodies/{names[g.body_id]}/{g.name}/shape" in objects
    animations = [c for c in commands if c["type"] == "set_animation"]
    assert len(animations) == 1
    assert len(animations[0]["animations"]) == model.nbody  # one track per body
    n_frames = {len(clip["clip"]["tracks"][0]["keys"]) for clip in animations[0]["animations"]}
    assert n_frames == {len(rollout.trajectory)}


def test_preference_pair_segments_are_aligned_and_labelled(tmp_path):
    import torch

    from labcore.sim.models import GaussianMLPPolicy
    from labcore.sim.policies import scripted_policy

    env_id = "metaworld/bin-picking-v3"
    env = make_env(env_id, max_episode_steps=30)
    policy = scripted_policy(env_id, 0.3)
    episodes = []
    for i, goal in enumerate((1, 2)):
        spec = EnvSpec(env_id, goal=goal, benchmark_seed=1000, max_episode_steps=30)
        episode = rollout_with_poses(make_env_from_spec(spec), policy, EpisodeJob(spec, seed=10 + i)).episode
        episode.episode_id = i
        episodes.append(episode)
    torch.manual_seed(0)
    current, reference = GaussianMLPPolicy(), GaussianMLPPolicy()
    path = tmp_path / "pair.rrd"
    record_pair(episodes[0], episodes[1], (5, 16), (10, 16), {"current": current, "reference": reference}, path, label=1.0)
    for side, (episode, start) in {"preferred": (episodes[0], 5), "rejected": (episodes[1], 10)}.items():
        assert len(rs.geometry_entities(path, f"pair/{side}")) == len(scene_parts(mujoco_handles(env)[0]))
        reward = rs.read_columns(path, f"series/{side}/reward")
        assert reward["step"] == list(range(1, 17))  # both segments renumbered from their start
        np.testing.assert_allclose([v[0] for v in reward["Scalars:scalars"]], episode.rewards[start:start + 16])
        logp = rs.read_columns(path, f"series/{side}/log_prob/current")["Scalars:scalars"]
        with torch.no_grad():
            expected = current.log_prob(torch.as_tensor(episode.observations[start:start + 16], dtype=torch.float32),
                                        torch.as_tensor(episode.sampled_actions[start:start + 16], dtype=torch.float32)).numpy()
        np.testing.assert_allclose([v[0] for v in logp], expected, rtol=1e-5)
        assert len(rs.read_columns(path, f"series/{side}/log_prob/reference")["step"]) == 16
        hand = rs.read_columns(path, f"pair/{side}/bodies/hand")
        assert hand["step"] == list(range(0, 17))
    assert "/pair/label" in rs.read_entities(path)
    with pytest.raises(ValueError, match="does not fit"):
        record_pair(episodes[0], episodes[1], (20, 16), (0, 5), {}, tmp_path / "bad.rrd")
    assert not (tmp_path / "bad.rrd").exists() and not list(tmp_path.glob(".bad.rrd*"))  # nothing half-written


def test_resimulation_refuses_an_episode_it_cannot_reproduce():
    env_id = "dmc/point_mass-easy"
    spec = EnvSpec(env_id, goal=0, max_episode_steps=20)
    from labcore.sim.policies import scripted_policy

    rollout = rollout_with_poses(make_env_from_spec(spec), scripted_policy(env_id, 0.2), EpisodeJob(spec, seed=4))
    again = resimulate(rollout.episode)
    np.testing.assert_allclose(again.xpos, rollout.trajectory.xpos, atol=1e-9)
    rollout.episode.actions[3] += 0.5  # a dataset whose actions do not produce its observations
    with pytest.raises(ReplayMismatchError, match="re-simulating"):
        resimulate(rollout.episode)


def test_method_comparison_side_by_side(tmp_path):
    import torch

    from labcore.sim.models import GaussianMLPPolicy, save_policy

    torch.manual_seed(0)
    a = save_policy(GaussianMLPPolicy(), tmp_path / "a.pt")
    path = tmp_path / "compare.rrd"
    out = record_comparison("metaworld/bin-picking-v3", {"bc": a, "dpo": GaussianMLPPolicy()}, path, goal=3, max_episode_steps=8, progress=False)
    assert set(out) == {"bc", "dpo"}
    assert out["bc"].episode.job.env.goal == out["dpo"].episode.job.env.goal == 3
    for name in out:
        assert rs.geometry_entities(path, name)
        assert len(rs.read_columns(path, f"series/{name}/log_prob/own_at_executed")["step"]) == 8


def test_action_mean_series_is_a_policys_own_mean_on_its_rollout_and_anothers_mean_elsewhere(tmp_path):
    """On a policy's own deterministic rollout its mean series is the recorded mean; on another policy's rollout it
    is that policy's forward pass at those states, unclipped."""
    import torch

    from labcore.sim.models import GaussianMLPPolicy, save_policy
    from labcore.sim.replay import action_mean_series

    torch.manual_seed(1)
    own, other = GaussianMLPPolicy(), GaussianMLPPolicy()
    with torch.no_grad():
        other.mean_net[-1].bias.fill_(3.0)  # a mean far outside the action box
    out = record_comparison("metaworld/bin-picking-v3", {"own": save_policy(own, tmp_path / "own.pt")}, tmp_path / "c.rrd", goal=1,
                            max_episode_steps=10, progress=False)
    episode = out["own"].episode
    np.testing.assert_allclose(action_mean_series(episode, own), episode.action_mean, rtol=0, atol=1e-6)
    elsewhere = action_mean_series(episode, other)
    assert elsewhere.shape == (10, 4)
    with torch.no_grad():
        expected = other.mean_net(torch.as_tensor(episode.observations[:-1], dtype=torch.float32)).numpy()
    np.testing.assert_allclose(elsewhere, expected, rtol=0, atol=1e-6)
    assert elsewhere.max() > 1.0, "unclipped"


def test_record_command(tmp_path, capsys):
    from labcore.__main__ import main

    rrd, html = tmp_path / "pm.rrd", tmp_path / "pm.html"
    assert main(["record", "--env", "dmc/point_mass-easy", "--policy", "scripted", "--episodes", "2", "--rrd", str(rrd),
                 "--html", str(html), "--max-steps", "10"]) == 0
    assert rs.geometry_entities(rrd, "episode_1") and external_references(html.read_text()) == []
    assert main(["record", "--env", "metaworld/no-such-task", "--policy", "scripted", "--rrd", str(tmp_path / "x.rrd")]) == 2
    assert "no-such-task" in capsys.readouterr().err
    assert main(["record", "--env", "dmc/point_mass-easy", "--policy", str(tmp_path / "missing.pt"), "--rrd", str(tmp_path / "x.rrd")]) == 2


def test_logging_overhead_benchmark_runs(tmp_path):
    from labcore.sim.replay import logging_overhead

    result = logging_overhead("dmc/point_mass-easy", steps=5, repeats=2, out_dir=tmp_path)
    assert set(result["median_s"]) == {"plain", "capture", "capture_and_rerun"}
    assert result["ratio_capture_and_rerun"] > 0 and len(result["times_s"]["plain"]) == 2
    assert sorted(p.name for p in tmp_path.glob("*.rrd")) == ["overhead_0.rrd", "overhead_1.rrd"]


def test_still_frames_are_images_of_the_episode():
    from labcore.sim.policies import scripted_policy
    from labcore.sim.replay import still_frames

    spec = EnvSpec("dmc/point_mass-easy", max_episode_steps=6)
    episode = rollout_with_poses(make_env_from_spec(spec), scripted_policy(spec.env_id, 0.1), EpisodeJob(spec, seed=2)).episode
    frames = still_frames(episode, [0, 6], width=64, height=48)
    assert [f.shape for f in frames] == [(48, 64, 3)] * 2 and frames[0].dtype == np.uint8
    assert np.abs(frames[0].astype(int) - frames[1].astype(int)).max() > 0  # the mass moved
    with pytest.raises(ValueError, match="steps must lie"):
        still_frames(episode, [7])


def test_sliders_are_a_clear_line_when_headless_and_widgets_when_live(monkeypatch, capsys):
    import ipywidgets as widgets

    from labcore.viz.notebook import sliders

    calls = []
    monkeypatch.setenv("LAB_HEADLESS", "1")
    assert sliders(lambda slip=0.1: calls.append(slip), slip=widgets.FloatSlider(value=0.1, description="slip")) is None
    assert "sliders for slip" in capsys.readouterr().out and calls == []
    monkeypatch.setenv("LAB_HEADLESS", "0")
    sliders(lambda slip=0.1: calls.append(slip), slip=widgets.FloatSlider(value=0.3, description="slip"))
    assert calls == [0.3]  # interact calls the function once with the sliders' values


def test_workspace_view_by_hand():
    from labcore.viz.mujoco_geometry import workspace_view

    # world body at the origin (ignored), two bodies spanning a 1 m box along x
    xpos = np.zeros((2, 3, 3))
    xpos[:, 1] = [0.0, 0.0, 0.0]
    xpos[:, 2] = [1.0, 0.0, 0.0]
    target, eye = workspace_view(xpos, direction=np.array([0.0, 0.0, 2.0]), margin=2.0)
    lo, hi = np.percentile([0.0, 0.0, 1.0, 1.0], [5, 95])
    np.testing.assert_allclose(target, [(lo + hi) / 2, 0, 0])
    np.testing.assert_allclose(eye - target, [0, 0, 2.0 * (hi - lo)])


def test_rerun_blueprint_has_one_plot_per_kind_of_series_and_a_framed_scene():
    from labcore.viz import rerun_scene as rs

    plots = rs.series_plots("series/episode_0", "episode_0")
    assert [view.name for view in plots.contents] == [f"episode_0: {kind}" for kind in rs.SERIES_PLOTS]
    view = rs.scene_view("episode_0", "episode_0", (np.array([0.0, 0.6, 0.2]), np.array([1.0, 1.2, 0.9])))
    assert view.properties["EyeControls3D"] is not None


def test_an_unanswered_query_shows_the_scenes_the_target_and_the_clock_but_no_outcome(tmp_path):
    """What the teacher panel records: both scenes with reach's target, the step and the time; no reward, success, action
    or log-probability series, and no returns in the text (a student could copy the answer from them)."""
    from labcore.sim.policies import scripted_policy

    env_id = "metaworld/reach-v3"
    episodes = []
    for i in range(2):  # twins: one goal, two noise draws
        spec = EnvSpec(env_id, goal=3, benchmark_seed=0, max_episode_steps=30)
        episode = rollout_with_poses(make_env_from_spec(spec), scripted_policy(env_id, 0.3), EpisodeJob(spec, seed=10 + i)).episode
        episode.episode_id = i
        episodes.append(episode)
    path = tmp_path / "query.rrd"
    record_pair(episodes[0], episodes[1], (10, 12), (10, 12), {}, path, label=None, sides=("left", "right"), outcome=False)
    entities = rs.read_entities(path)
    assert not [e for e in entities if e.startswith("/series")]
    world = body_names(mujoco_handles(make_env_from_spec(episodes[0].job.env))[0])[0]
    assert {f"/pair/left/bodies/{world}/site_goal", f"/pair/right/bodies/{world}/site_goal"} <= set(entities)
    clock = rs.read_columns(path, "pair/clock")
    assert clock["step"] == list(range(13))
    text = [t[0] if isinstance(t, list) else t for t in clock["TextDocument:text"]]
    assert text[0] == "step 0 of 12, 0.00 s" and text[-1].startswith("step 12 of 12, ")
    label = static_value(path, "pair/label", "TextDocument:text")
    label = label[0] if isinstance(label, list) else label
    assert "episode 0, steps 10..21" in label and "return" not in label and "success" not in label
    record_pair(episodes[0], episodes[1], (10, 12), (10, 12), {}, tmp_path / "shown.rrd", label=None)
    assert "return" in str(static_value(tmp_path / "shown.rrd", "pair/label", "TextDocument:text"))  # the same pair with its outcome
    with pytest.raises(ValueError, match="unanswered query"):
        record_pair(episodes[0], episodes[1], (10, 12), (10, 12), {}, tmp_path / "bad.rrd", label=1.0, outcome=False)
