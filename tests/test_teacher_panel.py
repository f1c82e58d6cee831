"""The student-as-teacher panel, driven through the widget API: every click saved at once, a restarted panel resumes,
and the file has the scripted teachers' format."""

import json

import numpy as np
import pytest

from labcore.data.labels import SegmentPairs, Teacher
from labcore.online.teacher_panel import TeacherPanel, agreement, labels_of, read_labels, scripted_labels
from labcore.sim.envs import EnvSpec, make_env_from_spec
from labcore.sim.policies import scripted_policy
from labcore.sim.replay import rollout_with_poses
from labcore.sim.rollouts import EpisodeJob

PAIRS = SegmentPairs(episode=np.array([[0, 1], [1, 2], [2, 0], [0, 2]]), start=np.array([[0, 5], [3, 3], [10, 0], [2, 2]]), length=8,
                     rewards=np.array([[np.full(8, 2.0), np.full(8, 1.0)], [np.full(8, 0.0), np.full(8, 3.0)],
                                       [np.full(8, 1.0), np.full(8, 1.0)], [np.full(8, 5.0), np.full(8, 4.0)]]))


def saved(path):
    return json.loads(path.read_text())["answers"]


def test_clicks_are_saved_one_by_one_and_a_new_panel_resumes(tmp_path):
    path = tmp_path / "labels.json"
    panel = TeacherPanel([], PAIRS, path, "metaworld/bin-picking-v3", show_scenes=False)
    assert saved(path) == [None] * 4 and "Query 1 of 4" in panel.header.value
    panel.buttons["left"].click()
    assert saved(path) == ["a", None, None, None]
    panel.buttons["right"].click()
    assert saved(path) == ["a", "b", None, None] and "Query 3 of 4" in panel.header.value
    del panel  # the notebook is closed here

    resumed = TeacherPanel([], PAIRS, path, "metaworld/bin-picking-v3", show_scenes=False)
    assert resumed.current == 2 and "Query 3 of 4" in resumed.header.value
    resumed.buttons["equal"].click()
    resumed.buttons["skip"].click()
    assert saved(path) == ["a", "b", "equal", "skip"]
    assert resumed.done and all(b.disabled for b in resumed.buttons.values()) and "All 4 queries answered" in resumed.header.value
    with pytest.raises(RuntimeError, match="answered already"):
        resumed.answer("a")
    index, y = labels_of(read_labels(path))
    assert index.tolist() == [0, 1, 2] and y.tolist() == [1.0, 0.0, 0.5]  # the skipped query is left out
    assert not list(tmp_path.glob(".labels.json*"))  # no temporary file left behind


def test_the_student_file_has_the_scripted_teachers_format(tmp_path):
    record = scripted_labels(Teacher(exact_ties="half"), "oracle", "metaworld/bin-picking-v3", PAIRS, np.random.default_rng(0))
    assert record["answers"] == ["a", "b", "equal", "a"]  # returns 16 > 8, 0 < 24, a tie, 40 > 32
    path = tmp_path / "student.json"
    panel = TeacherPanel([], PAIRS, path, "metaworld/bin-picking-v3", show_scenes=False)
    for button in ("left", "left", "equal", "right"):
        panel.buttons[button].click()
    student = read_labels(path)
    assert set(student) == set(record) and student["queries"] == record["queries"]
    assert agreement(student, record) == pytest.approx(1 / 3)  # decided by both: queries 0, 1, 3; agree on 0 only
    index_s, _ = labels_of(student)
    index_t, y_t = labels_of(record)
    assert index_t.tolist() == [0, 1, 2, 3] and y_t.tolist() == [1.0, 0.0, 0.5, 1.0]
    assert index_s.tolist() == [0, 1, 2, 3]


def test_damaged_or_foreign_labels_files_are_refused(tmp_path):
    path = tmp_path / "labels.json"
    path.write_text('{"format": "labcore.preference_labels/1", "queries": [1], "ans')
    with pytest.raises(ValueError, match="not valid JSON"):
        TeacherPanel([], PAIRS, path, "metaworld/bin-picking-v3", show_scenes=False)
    record = scripted_labels(Teacher(), "oracle", "metaworld/bin-picking-v3", PAIRS, np.random.default_rng(0))
    record["answers"][0] = "left"
    path.write_text(json.dumps(record))
    with pytest.raises(ValueError, match="unknown answers"):
        read_labels(path)
    path.write_text(json.dumps({"format": "labcore.preference_labels/1", "queries": [], "answers": []}))
    with pytest.raises(ValueError, match="needs the fields"):
        read_labels(path)
    other = SegmentPairs(episode=PAIRS.episode[:2], start=PAIRS.start[:2], length=8, rewards=PAIRS.rewards[:2])
    TeacherPanel([], other, tmp_path / "other.json", "metaworld/bin-picking-v3", show_scenes=False)
    with pytest.raises(ValueError, match="other queries"):
        TeacherPanel([], PAIRS, tmp_path / "other.json", "metaworld/bin-picking-v3", show_scenes=False)


def test_the_panel_shows_both_segments_in_one_rerun_recording(tmp_path):
    env_id = "metaworld/bin-picking-v3"
    policy = scripted_policy(env_id, 0.3)
    episodes = []
    for i in range(3):
        spec = EnvSpec(env_id, goal=i, benchmark_seed=1000, max_episode_steps=20)
        episode = rollout_with_poses(make_env_from_spec(spec), policy, EpisodeJob(spec, seed=i)).episode
        episode.episode_id = i
        episodes.append(episode)
    panel = TeacherPanel(episodes, PAIRS, tmp_path / "labels.json", env_id, show_scenes=True)
    import rerun_notebook

    first = panel.scene.children
    assert len(first) == 1 and isinstance(first[0], rerun_notebook.Viewer)  # the inline Rerun viewer of query 1
    panel.buttons["left"].click()
    assert len(panel.scene.children) == 1 and panel.scene.children[0] is not first[0] and saved(tmp_path / "labels.json")[0] == "a"


def test_an_online_run_learns_from_the_panels_answers(tmp_path):
    import torch

    from labcore.online.contrastive import OnlinePreferenceConfig
    from labcore.online.sac import SquashedGaussianActor
    from labcore.online.teacher_panel import PanelOnlineRun

    cfg = OnlinePreferenceConfig(max_episode_steps=20, segment=10, episodes_per_round=4, queries_per_round=3, updates_per_round=4,
                                 batch_size=4, hidden=(16,))
    torch.manual_seed(0)
    actor = SquashedGaussianActor(39, 4, cfg.hidden, cfg.log_std_bounds)
    before = [p.detach().clone() for p in actor.parameters()]
    run = PanelOnlineRun("metaworld/reach-v3", actor, cfg, rounds=2, labels_dir=tmp_path, seed=0, show_scenes=False, eval_episodes=1)
    assert len(run.evaluations) == 1 and "round 1 of 2" in run.status.value
    for _ in range(3):
        run.panel.buttons["left"].click()
    assert run.round == 1 and len(run.targets) == 3 and (tmp_path / "round0.json").exists()
    assert not all(torch.equal(a, b) for a, b in zip(before, actor.parameters()))  # the answers moved the policy
    run.panel.buttons["skip"].click()
    run.panel.buttons["right"].click()
    run.panel.buttons["equal"].click()
    assert run.done and [e[:2] for e in run.evaluations] == [(0, 0), (1, 3), (2, 5)] and "finished" in run.status.value
    assert read_labels(tmp_path / "round1.json")["answers"] == ["skip", "b", "equal"]
    # twins: each query compares one slot of two episodes that started in the same state
    pairs = run._round_pairs
    assert (pairs.episode[:, 0] // 2 == pairs.episode[:, 1] // 2).all() and (pairs.start[:, 0] == pairs.start[:, 1]).all()
    asked = {(min(e), max(e), s) for e, s in zip(pairs.episode.tolist(), pairs.start[:, 0].tolist())}
    assert len(asked) == len(pairs.episode)  # no query asked twice in a round
    first, second = run._episodes[pairs.episode[0, 0]], run._episodes[pairs.episode[0, 1]]
    assert np.array_equal(first.observations[0], second.observations[0])
    with pytest.raises(ValueError, match="not a Meta-World task"):
        PanelOnlineRun("dmc/point_mass-easy", actor, cfg, rounds=1, labels_dir=tmp_path, seed=0, show_scenes=False)


def test_a_restarted_online_panel_run_replays_the_answered_rounds(tmp_path):
    import torch

    from labcore.online.contrastive import OnlinePreferenceConfig
    from labcore.online.sac import SquashedGaussianActor
    from labcore.online.teacher_panel import PanelOnlineRun, click_for

    cfg = OnlinePreferenceConfig(max_episode_steps=20, segment=10, episodes_per_round=2, queries_per_round=2, updates_per_round=3,
                                 batch_size=4, hidden=(16,))

    def fresh():
        torch.manual_seed(0)
        return SquashedGaussianActor(39, 4, cfg.hidden, cfg.log_std_bounds)

    first = PanelOnlineRun("metaworld/reach-v3", fresh(), cfg, rounds=2, labels_dir=tmp_path, seed=1, show_scenes=False, eval_episodes=1)
    rng = np.random.default_rng(0)
    for _ in range(2):
        click_for(first.panel, Teacher(), rng)
    assert first.round == 1
    second = PanelOnlineRun("metaworld/reach-v3", fresh(), cfg, rounds=2, labels_dir=tmp_path, seed=1, show_scenes=False, eval_episodes=1)
    assert second.round == 1 and second.targets == first.targets  # round 0 was learned again from its file
    assert all(torch.equal(a, b) for a, b in zip(first.actor.parameters(), second.actor.parameters()))


def reach_twins(actor, starts, steps, seed):
    from labcore.online.teacher_panel import play_from

    episodes = []
    for k in range(starts):
        for twin in range(2):
            episode = play_from("metaworld/reach-v3", actor, k, 0, 1000 * seed + 2 * k + twin, steps)
            episode.episode_id = len(episodes)
            episodes.append(episode)
    return episodes


def test_same_start_pairs_are_distinct_twin_queries():
    import torch

    from labcore.online.sac import SquashedGaussianActor
    from labcore.online.teacher_panel import same_start_pairs

    torch.manual_seed(0)
    episodes = reach_twins(SquashedGaussianActor(39, 4, (16,), (-5.0, 2.0)), starts=3, steps=20, seed=0)
    starts = np.arange(6) // 2
    pairs = same_start_pairs(episodes, starts, 6, 10, np.random.default_rng(0))  # 3 twin pairs x 2 slots: every query once
    assert sorted((min(e), max(e), s) for e, s in zip(pairs.episode.tolist(), pairs.start[:, 0].tolist())) == [
        (0, 1, 0), (0, 1, 10), (2, 3, 0), (2, 3, 10), (4, 5, 0), (4, 5, 10)]
    assert (pairs.start[:, 0] == pairs.start[:, 1]).all() and (starts[pairs.episode[:, 0]] == starts[pairs.episode[:, 1]]).all()
    for (a, b), s, r in zip(pairs.episode, pairs.start[:, 0], pairs.rewards):
        np.testing.assert_array_equal(r, [episodes[a].rewards[s:s + 10], episodes[b].rewards[s:s + 10]])
        assert np.array_equal(episodes[a].observations[0], episodes[b].observations[0])  # twins start in one state
    swapped = [(p.episode[:, 0] > p.episode[:, 1]).mean() for p in (same_start_pairs(episodes, starts, 6, 10, np.random.default_rng(k))
                                                                        for k in range(1, 9))]
    assert 0.2 < np.mean(swapped) < 0.8  # sides in random order
    with pytest.raises(ValueError, match="7 distinct queries asked of 6"):
        same_start_pairs(episodes, starts, 7, 10, np.random.default_rng(0))
    with pytest.raises(ValueError, match="one start per episode"):
        same_start_pairs(episodes, starts[:4], 2, 10, np.random.default_rng(0))


def test_the_panel_reveals_the_true_answer_only_after_the_click(tmp_path):
    panel = TeacherPanel([], PAIRS, tmp_path / "labels.json", "metaworld/bin-picking-v3", show_scenes=False, reveal=True)
    assert "return" not in panel.header.value
    panel.buttons["right"].click()  # query 0: returns 16 (left) and 8 (right)
    assert "you said <b>right</b>; the larger true return was <b>left</b>" in panel.header.value and "Query 2 of 4" in panel.header.value
    quiet = TeacherPanel([], PAIRS, tmp_path / "quiet.json", "metaworld/bin-picking-v3", show_scenes=False)
    quiet.buttons["right"].click()
    assert "return" not in quiet.header.value  # a lesson that does not reveal never shows it


@pytest.mark.parametrize("seed", [0, 1])
def test_a_policy_trained_on_inverted_answers_ends_worse_than_on_good_ones(tmp_path, seed):
    """The student's answers decide the outcome: the panel driven by the oracle and by a teacher who has the task backwards,
    on the same twin queries of the lab's own reach episodes; offline PPL from the same start on each set of answers."""
    import torch

    from labcore.online.common import GoalEnvironments, evaluate_actor
    from labcore.online.contrastive import OnlinePreferenceConfig
    from labcore.online.sac import SquashedGaussianActor
    from labcore.online.teacher_panel import click_for, same_start_pairs, train_on_answers

    steps, segment = 100, 25
    cfg = OnlinePreferenceConfig(max_episode_steps=steps, segment=segment, batch_size=32, hidden=(64, 64))
    torch.manual_seed(seed)
    actor = SquashedGaussianActor(39, 4, cfg.hidden, cfg.log_std_bounds)
    episodes = reach_twins(actor, starts=12, steps=steps, seed=seed)
    pairs = same_start_pairs(episodes, np.arange(len(episodes)) // 2, 12 * (steps // segment), segment, np.random.default_rng(seed))
    envs = GoalEnvironments("metaworld/reach-v3", steps)
    final = {}
    for inverted in (False, True):
        panel = TeacherPanel(episodes, pairs, tmp_path / f"inverted{inverted}.json", "metaworld/reach-v3", show_scenes=False)
        rng = np.random.default_rng(seed)
        while not panel.done:
            click_for(panel, Teacher(), rng, inverted=inverted)
        trained = train_on_answers("ppl", actor, episodes, pairs, read_labels(panel.path), 300, cfg, seed)
        final[inverted] = evaluate_actor(envs, trained, 10, seed).mean_return
    start = evaluate_actor(envs, actor, 10, seed).mean_return
    assert final[True] < start < final[False], (start, final)


def test_training_on_answers_lowers_their_loss_and_ignores_unanswered_records(tmp_path):
    import torch

    from labcore.online.contrastive import OnlinePreferenceConfig
    from labcore.online.sac import SquashedGaussianActor
    from labcore.online.teacher_panel import answers_loss, new_labels_record, same_start_pairs, train_on_answers

    cfg = OnlinePreferenceConfig(max_episode_steps=20, segment=10, batch_size=8, hidden=(16,))
    torch.manual_seed(0)
    actor = SquashedGaussianActor(39, 4, cfg.hidden, cfg.log_std_bounds)
    episodes = reach_twins(actor, starts=3, steps=20, seed=0)
    pairs = same_start_pairs(episodes, np.arange(6) // 2, 6, 10, np.random.default_rng(0))
    record = scripted_labels(Teacher(), "oracle", "metaworld/reach-v3", pairs, np.random.default_rng(0))
    for method in ("ppl", "cpl"):
        trained = train_on_answers(method, actor, episodes, pairs, record, 50, cfg, 0)
        assert answers_loss(method, trained, episodes, pairs, record, cfg) < answers_loss(method, actor, episodes, pairs, record, cfg)
    empty = new_labels_record("metaworld/reach-v3", pairs, "nobody")
    untouched = train_on_answers("ppl", actor, episodes, pairs, empty, 50, cfg, 0)
    assert all(torch.equal(a, b) for a, b in zip(actor.parameters(), untouched.parameters())) and untouched is not actor
    assert np.isnan(answers_loss("ppl", actor, episodes, pairs, empty, cfg))
    other = same_start_pairs(episodes, np.arange(6) // 2, 6, 10, np.random.default_rng(5))
    with pytest.raises(ValueError, match="other queries"):
        train_on_answers("ppl", actor, episodes, other, record, 5, cfg, 0)
