"""PEBBLE at B-Pref's sizes against a bare torch SAC update loop of the same sizes, and what a paper cell costs.

    python -m labcore.benchmarks.pebble_speed [--threads 1] [--steps 10000] [--unsup-steps 3000]
        [--out assets/results/benchmark_pebble_speed_bpref.json]

PEBBLE makes one SAC update per environment step, so the fastest it can run is
the rate of SAC's update alone. The baseline here is that update written out in
plain torch (:func:`bare_sac_updates_per_second`, CleanRL's shape: two critics,
their targets, a tanh-Gaussian actor, a learned temperature, Adam, minibatches
drawn from tensors already in memory), at B-Pref's Meta-World sizes
(:data:`labcore.online.pebble.BPREF_METAWORLD_SAC`: 3x256 networks, batch 512). It
shares no code with :mod:`labcore.online.sac`. Then a short PEBBLE run with
:data:`labcore.online.pebble.BPREF_METAWORLD` is timed step by step, and each phase's
rate is printed with its ratio to the baseline (the learned-reward phase, one
update per step, is almost the whole of a run; the issue's aim is at least 0.5):

* random actions (``seed_steps``), no updates;
* unsupervised pre-training, one update per step on the state-entropy reward
  (its k-nearest-neighbour search over every stored state grows with the buffer);
* the learned reward: environment step, reward prediction, SAC update, and the
  feedback sessions (query, label, reward fit, relabelling) as they come.

From the phase rates and the time of one evaluation episode it prints the cost
of one paper cell (``--total-steps``, ``--eval-every``, ``--eval-episodes``), so
that the study's total can be stated before it runs. Timings only: nothing here
is asserted.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import math
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import torch
from torch import nn


def bare_sac_updates_per_second(obs_dim: int, act_dim: int, hidden: tuple[int, ...], batch_size: int, updates: int, seed: int = 0,
                                lr: float = 3e-4, buffer_size: int = 10_000) -> float:
    """SAC updates per second of a plain-torch loop (critics, actor, temperature, Polyak targets every second update)."""
    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)

    def mlp(inputs: int, outputs: int) -> nn.Sequential:
        layers, width = [], inputs
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        return nn.Sequential(*layers, nn.Linear(width, outputs))

    actor, q1, q2 = mlp(obs_dim, 2 * act_dim), mlp(obs_dim + act_dim, 1), mlp(obs_dim + act_dim, 1)
    q1_target, q2_target = copy.deepcopy(q1), copy.deepcopy(q2)
    log_alpha = torch.tensor(math.log(0.1), requires_grad=True)
    critic_opt = torch.optim.Adam([*q1.parameters(), *q2.parameters()], lr=lr)
    actor_opt, alpha_opt = torch.optim.Adam(actor.parameters(), lr=lr), torch.optim.Adam([log_alpha], lr=lr)
    obs, next_obs = torch.randn(buffer_size, obs_dim, generator=generator), torch.randn(buffer_size, obs_dim, generator=generator)
    actions = torch.rand(buffer_size, act_dim, generator=generator) * 2 - 1
    rewards, done = torch.randn(buffer_size, generator=generator), torch.zeros(buffer_size)

    def policy(o: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, log_std = actor(o).chunk(2, -1)
        std = log_std.clamp(-5, 2).exp()
        u = mu + std * torch.randn(mu.shape, generator=generator)
        a = torch.tanh(u)
        logp = (-0.5 * ((u - mu) / std) ** 2 - std.log() - 0.5 * math.log(2 * math.pi) - torch.log1p(-a.pow(2) + 1e-6)).sum(-1)
        return a, logp

    def update(i: int) -> None:
        idx = torch.randint(buffer_size, (batch_size,), generator=generator)
        o, a, r, o2, d = obs[idx], actions[idx], rewards[idx], next_obs[idx], done[idx]
        alpha = log_alpha.exp().detach()
        with torch.no_grad():
            a2, logp2 = policy(o2)
            x2 = torch.cat([o2, a2], -1)
            target = r + 0.99 * (1 - d) * (torch.min(q1_target(x2), q2_target(x2)).squeeze(-1) - alpha * logp2)
        x = torch.cat([o, a], -1)
        critic_loss = ((q1(x).squeeze(-1) - target) ** 2).mean() + ((q2(x).squeeze(-1) - target) ** 2).mean()
        critic_opt.zero_grad()
        critic_loss.backward()
        critic_opt.step()
        new_a, logp = policy(o)
        xn = torch.cat([o, new_a], -1)
        actor_loss = (alpha * logp - torch.min(q1(xn), q2(xn)).squeeze(-1)).mean()
        actor_opt.zero_grad()
        actor_loss.backward()
        actor_opt.step()
        alpha_loss = -(log_alpha.exp() * (logp.detach() - act_dim)).mean()
        alpha_opt.zero_grad()
        alpha_loss.backward()
        alpha_opt.step()
        if i % 2 == 0:
            with torch.no_grad():
                for net, target_net in ((q1, q1_target), (q2, q2_target)):
                    for p, p_target in zip(net.parameters(), target_net.parameters()):
                        p_target.lerp_(p, 0.005)

    for i in range(10):  # warm-up: the first calls allocate
        update(i)
    started = time.perf_counter()
    for i in range(updates):
        update(i)
    return updates / (time.perf_counter() - started)


class StepClock:
    """A progress object for :func:`labcore.online.pebble.run_pebble` that stamps the time of every step."""

    def __init__(self) -> None:
        self.stamps = [time.perf_counter()]

    def update(self, n: int = 1) -> None:
        self.stamps.extend([time.perf_counter()] * n)


def phase_rates(stamps: list[float], seed_steps: int, unsup_steps: int) -> dict[str, float]:
    """Steps per second of each phase from per-step time stamps ``[steps + 1]`` (the first is the loop's start)."""
    t = np.asarray(stamps)
    edges = {"random": (0, seed_steps), "unsupervised": (seed_steps, seed_steps + unsup_steps),
             "learned_reward": (seed_steps + unsup_steps, len(t) - 1)}
    return {name: (b - a) / (t[b] - t[a]) for name, (a, b) in edges.items() if b > a}


def main(argv=None) -> int:
    from labcore.core.atomic import write_json_atomic
    from labcore.data.labels import Teacher
    from labcore.online.common import GoalEnvironments, evaluate_actor
    from labcore.online.pebble import BPREF_METAWORLD, run_pebble
    from labcore.online.sac import SACAgent

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="metaworld/reach-v3")
    p.add_argument("--threads", type=int, default=1, help="torch threads (the study runs its cells on one thread each)")
    p.add_argument("--steps", type=int, default=10_000, help="environment steps of the timed PEBBLE run")
    p.add_argument("--unsup-steps", type=int, default=3000, help="its unsupervised phase (B-Pref: 9000)")
    p.add_argument("--updates", type=int, default=300, help="updates of the bare SAC loop")
    p.add_argument("--total-steps", type=int, default=200_000, help="a paper cell's environment steps, for its cost")
    p.add_argument("--eval-every", type=int, default=10_000)
    p.add_argument("--eval-episodes", type=int, default=20)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    config = BPREF_METAWORLD
    sac = config.sac
    envs = GoalEnvironments(args.env, config.max_episode_steps)
    bare = bare_sac_updates_per_second(envs.observation_size, envs.action_size, sac.hidden, sac.batch_size, args.updates)
    print(f"bare torch SAC update ({sac.hidden}, batch {sac.batch_size}, {args.threads} thread(s)): {bare:.1f}/s", flush=True)
    agent = SACAgent(envs.observation_size, envs.action_size, sac, 0)
    started = time.perf_counter()
    evaluate_actor(GoalEnvironments(args.env, config.max_episode_steps), agent.actor, 2, 0)
    eval_episode_s = (time.perf_counter() - started) / 2
    run_config = dataclasses.replace(config, total_steps=args.steps, unsup_steps=args.unsup_steps, max_feedback=100,
                                     eval_every=args.steps + 1, eval_episodes=1)
    print(f"PEBBLE at B-Pref's sizes: {args.steps} steps ({config.seed_steps} random, {args.unsup_steps} unsupervised, "
          f"then the learned reward with a feedback session every {config.interact_every})", flush=True)
    clock = StepClock()
    run_pebble(args.env, run_config, Teacher(), 0, progress=clock)
    rates = phase_rates(clock.stamps, config.seed_steps, args.unsup_steps)
    for name, rate in rates.items():
        print(f"  {name}: {rate:.1f} steps/s ({rate / bare:.2f} of the bare SAC update rate)")
    learned = args.total_steps - config.seed_steps - config.unsup_steps
    cell_s = (config.seed_steps / rates["random"] + config.unsup_steps / rates["unsupervised"] + learned / rates["learned_reward"]
              + (args.total_steps // args.eval_every + 1) * args.eval_episodes * eval_episode_s)
    print(f"one evaluation episode ({config.max_episode_steps} steps): {eval_episode_s:.2f} s; one paper cell "
          f"({args.total_steps} steps, B-Pref's {config.unsup_steps} unsupervised): about {cell_s / 3600:.2f} h on {args.threads} thread(s)")
    if args.out:
        command = (f"python -m labcore.benchmarks.pebble_speed --threads {args.threads} --steps {args.steps} --unsup-steps {args.unsup_steps} "
                   f"--total-steps {args.total_steps} --out {args.out}")
        write_json_atomic(args.out, {"env_id": args.env, "threads": args.threads, "sac": dataclasses.asdict(sac),
                                     "bare_sac_updates_per_s": round(bare, 1), "pebble_steps_per_s": {k: round(v, 1) for k, v in rates.items()},
                                     "ratio_to_bare": {k: round(v / bare, 3) for k, v in rates.items()},
                                     "eval_episode_s": round(eval_episode_s, 3), "paper_cell_hours": round(cell_s / 3600, 2),
                                     "paper_cell": {"total_steps": args.total_steps, "eval_every": args.eval_every, "eval_episodes": args.eval_episodes},
                                     "command": command})
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
