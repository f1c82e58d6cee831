"""The student as the teacher: a JupyterLab panel that shows two segments and records which one is better (notebook 07).

The panel (:class:`TeacherPanel`, ipywidgets) shows a query's two segments side
by side in one Rerun recording (:func:`labcore.sim.replay.record_pair`: both
re-simulated from their episodes, on one ``step`` timeline, so they play in
step), and four buttons: left better, right better, equal, skip. Every answer
is written at once to a labels file (atomic replace, so closing the notebook or
a crash loses no answer and never leaves half a file); a panel opened on an
existing file starts at the first unanswered query.

The file has one format whoever answers (:func:`scripted_labels` writes it for
a B-Pref teacher): the queries as (episode, start) pairs of ``length`` steps and,
per query, ``"a"``, ``"b"``, ``"equal"``, ``"skip"`` or ``null`` (not asked yet).
:func:`labels_of` turns it into the lab's training targets ``y = P(a preferred)``
(1, 0, 0.5) with the skipped and unasked queries left out, exactly as
:meth:`labcore.data.labels.Teacher.label` returns a scripted teacher's.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from labcore.core.atomic import read_json_object, write_json_atomic
from labcore.data.labels import SegmentPairs, Teacher

LABELS_FORMAT = "labcore.preference_labels/1"
ANSWERS = ("a", "b", "equal", "skip")
"""What a query's entry may hold once asked; ``None`` means not asked yet."""
_TARGET = {"a": 1.0, "b": 0.0, "equal": 0.5}
_BUTTONS = {"left": "a", "right": "b", "equal": "equal", "skip": "skip"}


def new_labels_record(env_id: str, pairs: SegmentPairs, teacher: str) -> dict:
    """An empty labels record for ``pairs`` (each query: two episode indices and starts, ``pairs.length`` steps)."""
    return {"format": LABELS_FORMAT, "env_id": env_id, "teacher": teacher, "length": int(pairs.length),
            "queries": [{"episode_a": int(e[0]), "start_a": int(s[0]), "episode_b": int(e[1]), "start_b": int(s[1])}
                        for e, s in zip(pairs.episode, pairs.start)],
            "answers": [None] * len(pairs.episode)}


def answers_from_teacher(labels: np.ndarray, answered: np.ndarray) -> list[str]:
    """A scripted teacher's ``(labels, answered)`` (:meth:`Teacher.label`) as the file's answers."""
    return ["skip" if not ok else {1.0: "a", 0.0: "b", 0.5: "equal"}[float(y)] for y, ok in zip(labels, answered)]


def scripted_labels(teacher: Teacher, name: str, env_id: str, pairs: SegmentPairs, rng: np.random.Generator) -> dict:
    """The labels record a scripted teacher would leave after answering every query (the headless stand-in for the panel)."""
    record = new_labels_record(env_id, pairs, name)
    labels, answered = teacher.label(pairs.rewards, rng)
    record["answers"] = answers_from_teacher(labels, answered)
    return record


def read_labels(path: str | os.PathLike) -> dict:
    """A labels file, checked: its format, one answer per query, and only known answers."""
    record = read_json_object(path, "delete it to start the labelling again, or restore it from a copy.")
    if record.get("format") != LABELS_FORMAT:
        raise ValueError(f"{path}: not a labels file of format {LABELS_FORMAT!r} (found {record.get('format')!r}).")
    missing = sorted({"env_id", "teacher", "length", "queries", "answers"} - set(record))
    if missing:
        raise ValueError(f"{path}: a labels file needs the fields {missing}; delete it to start the labelling again.")
    queries, answers = record.get("queries"), record.get("answers")
    if not isinstance(queries, list) or not isinstance(answers, list) or len(queries) != len(answers):
        raise ValueError(f"{path}: 'queries' and 'answers' must be lists of the same length.")
    bad = [a for a in answers if a is not None and a not in ANSWERS]
    if bad:
        raise ValueError(f"{path}: unknown answers {sorted(set(map(str, bad)))}; each must be one of {ANSWERS} or null.")
    return record


def labels_of(record: dict) -> tuple[np.ndarray, np.ndarray]:
    """``(query indices [Q], y [Q])`` of the answered, not skipped, queries; ``y = P(a preferred)``."""
    keep = [i for i, a in enumerate(record["answers"]) if a in _TARGET]
    return np.asarray(keep, dtype=int), np.asarray([_TARGET[record["answers"][i]] for i in keep], dtype=np.float64)


def agreement(record: dict, reference: dict) -> float:
    """Share of queries both records decided (``a`` or ``b``) on which they agree (``nan`` if none)."""
    if record["queries"] != reference["queries"]:
        raise ValueError("the two labels records ask different queries.")
    both = [(a, b) for a, b in zip(record["answers"], reference["answers"]) if a in ("a", "b") and b in ("a", "b")]
    return float(np.mean([a == b for a, b in both])) if both else float("nan")


def reveal_text(answer: str, rewards: np.ndarray) -> str:
    """What the panel says after a click when it reveals answers: the given ``answer`` beside the side with the larger
    true return of the query's ``rewards [2, H]``."""
    returns = np.asarray(rewards, dtype=np.float64).sum(-1)
    truth = "left" if returns[0] > returns[1] else "right" if returns[1] > returns[0] else "neither"
    said = {"a": "left", "b": "right", "equal": "equally good", "skip": "skip"}[answer]
    return (f"Last query: you said <b>{said}</b>; the larger true return was <b>{truth}</b> "
            f"(left {returns[0]:.1f}, right {returns[1]:.1f}).")


class TeacherPanel:
    """Ask a person ``pairs`` one query at a time; answers go to ``labels_path`` as they are given.

    ``episodes``: the :class:`labcore.sim.rollouts.Episode` s the pairs index (re-simulated for the view).
    ``show_scenes=False`` skips the 3D view (the tests click through the panel without rendering).
    ``buttons`` maps ``left``, ``right``, ``equal``, ``skip`` to the ipywidgets buttons (``panel.buttons['left'].click()``).

    The view shows what a person judging the query would see: the two scenes with the target drawn, the step and the
    time, and no reward, return or success flag (:func:`labcore.sim.replay.record_pair` with ``outcome=False``).
    ``reveal=True`` says after each click which segment had the larger true return (for a lesson that shows the
    agreement as the student goes); never before the click.
    """

    def __init__(self, episodes, pairs: SegmentPairs, labels_path: str | os.PathLike, env_id: str, show_scenes: bool = True,
                 height: int = 420, on_done=None, reveal: bool = False):
        import ipywidgets as widgets

        self.on_done = on_done  # called with the labels record once the last query is answered (PanelOnlineRun learns then)
        self.episodes, self.pairs, self.path, self.show_scenes, self.height = episodes, pairs, Path(labels_path), show_scenes, height
        self.reveal, self.revealed = reveal, ""
        if self.path.exists():
            self.record = read_labels(self.path)
            if self.record["queries"] != new_labels_record(env_id, pairs, "student")["queries"] or self.record["env_id"] != env_id:
                raise ValueError(f"{self.path} holds answers to other queries; give the panel a new labels file.")
        else:
            self.record = new_labels_record(env_id, pairs, "student")
            write_json_atomic(self.path, self.record)
        self.header = widgets.HTML()
        self.scene = widgets.Box(layout=widgets.Layout(min_height=f"{height}px"))
        self.buttons = {name: widgets.Button(description=text, layout=widgets.Layout(width="150px"))
                        for name, text in (("left", "left is better"), ("right", "right is better"), ("equal", "equally good"), ("skip", "skip"))}
        for name, button in self.buttons.items():
            button.on_click(lambda _button, answer=_BUTTONS[name]: self.answer(answer))
        self.widget = widgets.VBox([self.header, self.scene, widgets.HBox(list(self.buttons.values()))])
        self.current = self._first_unanswered()
        self._show()

    def _first_unanswered(self) -> int | None:
        return next((i for i, a in enumerate(self.record["answers"]) if a is None), None)

    @property
    def done(self) -> bool:
        return self.current is None

    def answer(self, answer: str) -> None:
        """Record ``answer`` (``a``, ``b``, ``equal`` or ``skip``) for the current query, save, move on."""
        if answer not in ANSWERS:
            raise ValueError(f"answer must be one of {ANSWERS}; got {answer!r}.")
        if self.done:
            raise RuntimeError("every query is answered already.")
        self.record["answers"][self.current] = answer
        write_json_atomic(self.path, self.record)
        if self.reveal:
            self.revealed = reveal_text(answer, self.pairs.rewards[self.current])
        self.current = self._first_unanswered()
        self._show()
        if self.done and self.on_done is not None:
            self.on_done(self.record)

    def _show(self) -> None:
        answered = sum(a is not None for a in self.record["answers"])
        total = len(self.record["answers"])
        for button in self.buttons.values():
            button.disabled = self.done
        before = f"{self.revealed}<br>" if self.revealed else ""
        if self.done:
            self.header.value = before + f"<b>All {total} queries answered.</b> The labels are in <code>{self.path.name}</code>."
            self.scene.children = ()
            return
        self.header.value = before + (f"<b>Query {self.current + 1} of {total}</b> ({answered} answered). Which segment does the task better? "
                                      "Both start from the same situation and play on one step counter: drag the timeline to compare "
                                      "them step by step.")
        if self.show_scenes:
            self._render(self.current)

    def _render(self, index: int) -> None:
        from labcore.sim.replay import record_pair
        from labcore.viz.notebook import InlineViewer

        (ea, eb), (sa, sb), H = self.pairs.episode[index], self.pairs.start[index], self.pairs.length
        with tempfile.TemporaryDirectory() as tmp:
            rrd = Path(tmp) / "query.rrd"
            record_pair(self.episodes[ea], self.episodes[eb], (int(sa), H), (int(sb), H), {}, rrd, label=None, sides=("left", "right"),
                        outcome=False)
            data = rrd.read_bytes()
        viewer = InlineViewer(height=self.height)  # a fresh viewer per query: the previous query's recording goes with it
        viewer.send_rrd(data)
        self.scene.children = (viewer.widget,)


def same_start_pairs(episodes, starts, n: int, length: int, rng: np.random.Generator) -> SegmentPairs:
    """``n`` different queries, each the same ``length``-step slot of two episodes that began from the same situation.

    ``starts [E]`` names the situation (goal and initial state) episode ``i`` began from; two episodes with the same
    start are *twins*, whether one policy played both (with different action noise) or two policies did. Comparing the
    same slot of twins leaves only how they acted to judge: the answer follows the regret of the actions, as CPL and
    PPL assume, instead of where and when a segment was cut. Drawn without replacement over every (twin pair, slot), so
    no query is asked twice; each query's sides in random order. ``rewards`` are kept for a scripted teacher and for
    revealing the answer after a click, never shown before it.
    """
    starts = np.asarray(starts)
    if len(starts) != len(episodes):
        raise ValueError(f"one start per episode: {len(episodes)} episodes, {len(starts)} starts.")
    slots = min(len(ep) for ep in episodes) // length
    candidates = [(i, j, k) for i in range(len(episodes)) for j in range(i + 1, len(episodes)) if starts[i] == starts[j]
                  for k in range(slots)]
    if n > len(candidates):
        raise ValueError(f"{n} distinct queries asked of {len(candidates)} (twin pair, slot) combinations; ask fewer, or play more "
                         "episodes from each start.")
    if not candidates:
        raise ValueError("no two episodes share a start: twin queries need at least two episodes per start.")
    chosen = np.asarray(candidates)[rng.choice(len(candidates), size=n, replace=False)]
    swap = rng.random(n) < 0.5
    first, second = np.where(swap, chosen[:, 1], chosen[:, 0]), np.where(swap, chosen[:, 0], chosen[:, 1])
    start = np.stack([chosen[:, 2], chosen[:, 2]], axis=1) * length
    rewards = np.stack([[episodes[a].rewards[s:s + length], episodes[b].rewards[s:s + length]]
                        for a, b, s in zip(first, second, start[:, 0])]).reshape(n, 2, length)
    return SegmentPairs(episode=np.stack([first, second], axis=1), start=start, length=length, rewards=rewards)


def play_from(env_id: str, actor, goal: int, benchmark_seed: int, seed: int, max_episode_steps: int):
    """One episode of ``actor`` (a squashed-Gaussian actor) from ``goal`` of ``benchmark_seed``, its action noise from ``seed``,
    with the body poses the panel re-simulates (:class:`labcore.sim.rollouts.Episode`)."""
    from labcore.sim.envs import EnvSpec, make_env_from_spec
    from labcore.sim.replay import rollout_with_poses
    from labcore.sim.rollouts import EpisodeJob

    spec = EnvSpec(env_id, goal=goal, benchmark_seed=benchmark_seed, max_episode_steps=max_episode_steps)
    return rollout_with_poses(make_env_from_spec(spec), actor, EpisodeJob(spec, seed=seed)).episode


def train_on_answers(method: str, actor, episodes, pairs: SegmentPairs, record: dict, updates: int, config, seed: int):
    """A copy of ``actor`` after ``updates`` steps of offline ``method`` (``ppl`` or ``cpl``, :func:`labcore.online.contrastive.train_on_pairs`)
    on the answered queries of a labels ``record`` about ``pairs`` of ``episodes`` (played by squashed-Gaussian actors,
    so each segment's label is its actor's distribution). With no answer the copy is returned untrained."""
    import copy

    import torch

    from labcore.online.common import segments_of_pairs
    from labcore.online.contrastive import train_on_pairs

    if record["queries"] != new_labels_record(record["env_id"], pairs, "")["queries"]:
        raise ValueError("the labels record answers other queries than these pairs.")
    trained = copy.deepcopy(actor)
    keep, y = labels_of(record)
    if len(keep):
        torch.manual_seed(seed)
        store, index = segments_of_pairs(episodes, pairs, squashed_gaussian_labels=True)
        train_on_pairs(method, trained, torch.optim.Adam(trained.parameters(), lr=config.lr), store, index[keep], y, updates, config,
                       np.random.default_rng(seed))
    return trained


def answers_loss(method: str, actor, episodes, pairs: SegmentPairs, record: dict, config) -> float:
    """The mean loss of ``method`` (:func:`labcore.online.contrastive.online_pair_loss`) of ``actor`` on the answered queries of a
    labels ``record`` about ``pairs`` of ``episodes``: what :func:`train_on_answers` lowers (``nan`` with no answer)."""
    import torch

    from labcore.online.common import segments_of_pairs
    from labcore.online.contrastive import online_pair_loss, pair_batch

    keep, y = labels_of(record)
    if not len(keep):
        return float("nan")
    store, index = segments_of_pairs(episodes, pairs, squashed_gaussian_labels=True)
    with torch.no_grad():
        return float(online_pair_loss(method, actor, pair_batch(store, index[keep, 0], index[keep, 1], y), config))


def click_for(panel: TeacherPanel, teacher: Teacher, rng: np.random.Generator, inverted: bool = False) -> str:
    """Let a scripted teacher press the button for the panel's current query (headless runs and tests); returns the button.
    ``inverted``: press the other side (a teacher who has the task backwards; ties and skips unchanged)."""
    labels, answered = teacher.label(panel.pairs.rewards[panel.current][None], rng)
    button = "skip" if not answered[0] else {1.0: "left", 0.0: "right", 0.5: "equal"}[float(labels[0])]
    if inverted:
        button = {"left": "right", "right": "left"}.get(button, button)
    panel.buttons[button].click()
    return button


class PanelOnlineRun:
    """A short online PPL (or CPL) run whose queries a person answers in the panel, round by round.

    Each round: ``config.episodes_per_round`` episodes of the current policy, in twins (same goal and initial state,
    different action noise; Meta-World tasks, whose reset is the same for a goal whatever the seed),
    ``config.queries_per_round`` distinct twin queries (:func:`same_start_pairs`) in a :class:`TeacherPanel` (labels file ``round<k>.json`` under
    ``labels_dir``); when the last one is answered the policy makes ``config.updates_per_round`` steps on every answer
    so far (:func:`labcore.online.contrastive.train_on_pairs`), is evaluated, and the next round's queries appear. Started
    again on the same folder it replays the rounds already answered (same seeds, same episodes, same queries).
    ``evaluations`` holds ``(round, queries answered, Evaluation)``, starting with the policy before any answer.
    """

    def __init__(self, env_id: str, actor, config, rounds: int, labels_dir: str | os.PathLike, seed: int, method: str = "ppl",
                 show_scenes: bool = True, eval_episodes: int = 10):
        import ipywidgets as widgets
        import torch

        from labcore.online.common import GoalEnvironments, SegmentStore, evaluate_actor
        from labcore.sim.envs import check_env_id

        if check_env_id(env_id)[0] != "metaworld":
            raise ValueError(f"the panel's online run pairs twin episodes of one Meta-World goal; {env_id!r} is not a Meta-World task.")
        if config.episodes_per_round % 2:
            raise ValueError("episodes_per_round must be even (episodes run in twins).")
        self.env_id, self.actor, self.config, self.rounds, self.seed, self.method = env_id, actor, config, rounds, seed, method
        self.labels_dir, self.show_scenes = Path(labels_dir), show_scenes
        self.optimizer = torch.optim.Adam(actor.parameters(), lr=config.lr)
        self.store, self.pairs, self.targets = SegmentStore(config.segment), [], []
        self.rng = np.random.default_rng(seed)
        self._eval_envs, self._eval_episodes, self._evaluate = GoalEnvironments(env_id, config.max_episode_steps), eval_episodes, evaluate_actor
        self.evaluations = [(0, 0, evaluate_actor(self._eval_envs, actor, eval_episodes, seed))]
        self.round = 0
        self.status = widgets.HTML()
        self.slot = widgets.Box()
        self.widget = widgets.VBox([self.status, self.slot])
        self._start_round()

    @property
    def done(self) -> bool:
        return self.round >= self.rounds

    def _start_round(self) -> None:
        from labcore.online.common import episode_seed
        from labcore.sim.envs import GOALS_PER_SEED

        cfg, episodes = self.config, []
        for e in range(cfg.episodes_per_round):
            situation = self.round * cfg.episodes_per_round // 2 + e // 2
            episode = play_from(self.env_id, self.actor, situation % GOALS_PER_SEED, 0,
                                episode_seed(self.seed, "train", self.round * cfg.episodes_per_round + e), cfg.max_episode_steps)
            episode.episode_id = e
            episodes.append(episode)
        self._episodes = episodes
        # distinct twin queries: the same slot of episodes 2k and 2k + 1, no query twice
        self._round_pairs = same_start_pairs(episodes, np.arange(cfg.episodes_per_round) // 2, cfg.queries_per_round, cfg.segment, self.rng)
        self.panel = TeacherPanel(episodes, self._round_pairs, self.labels_dir / f"round{self.round}.json", self.env_id,
                                  show_scenes=self.show_scenes, on_done=self._learn)
        self.slot.children = (self.panel.widget,)
        self._say()
        if self.panel.done:  # a labels file of an earlier session answered this round already: learn from it and go on
            self._learn(self.panel.record)

    def _say(self) -> None:
        last = self.evaluations[-1]
        text = f"round {min(self.round + 1, self.rounds)} of {self.rounds}; last evaluation: success {last[2].success:.0%}, return {last[2].mean_return:.0f}"
        self.status.value = f"<b>Online {self.method.upper()} with you as the teacher</b>: " + ("finished; " if self.done else "") + text

    def _learn(self, record: dict) -> None:
        from labcore.online.common import segments_of_pairs
        from labcore.online.contrastive import train_on_pairs

        keep, y = labels_of(record)
        round_store, index = segments_of_pairs(self._episodes, self._round_pairs, squashed_gaussian_labels=True)  # the actor's own episodes
        offset = len(self.store)
        for i in range(len(round_store)):
            self.store.add_segment(round_store.obs[i], round_store.actions[i], round_store.true_rewards[i], round_store.behaviour_log_prob[i],
                                   self.round, label_mean=round_store.label_mean[i], label_std=round_store.label_std[i])
        self.pairs.extend((index[keep] + offset).tolist())
        self.targets.extend(y.tolist())
        if self.pairs:
            train_on_pairs(self.method, self.actor, self.optimizer, self.store, np.asarray(self.pairs), np.asarray(self.targets),
                           self.config.updates_per_round, self.config, self.rng)
        self.round += 1
        self.evaluations.append((self.round, len(self.targets), self._evaluate(self._eval_envs, self.actor, self._eval_episodes, self.seed)))
        if self.done:
            self.slot.children = ()
            self._say()
        else:
            self._start_round()
