"""Online PPL's minibatch update in one forward pass against the four passes it made before, at the paper's sizes.

    python -m labcore.benchmarks.online_pair_loss_speed [--threads 1] [--updates 100]
        [--out assets/results/benchmark_online_pair_loss.json]

An online PPL update scores both segments of 64 answered pairs of 50 steps
(:data:`labcore.studies.equal_feedback.ONLINE_SCALES` ``"paper"``: the exact KL, look-ahead 1) with an actor of 256x256 units
on reach's observations. :func:`labcore.online.contrastive.online_pair_loss` runs the actor once over both sides and takes
the log-densities and the KL from the same ``(mu, std)``. The baseline, :func:`four_pass_loss`, is the loss as it was
written before: the log-density of each side and the KL of each side, each from its own call of the actor. Both
are timed on the same minibatches, as full Adam steps (forward, backward, step), side by side in this process, and
the ratio is printed. Timings only: that the two give the same loss and gradient is a test
(``tests/test_online.py``).
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from labcore.learn.objectives import ppl_pair_loss
from labcore.online.contrastive import OnlinePreferenceConfig, online_kl_steps, online_pair_loss
from labcore.online.sac import SquashedGaussianActor


def four_pass_loss(actor: SquashedGaussianActor, segments: dict[str, torch.Tensor], config: OnlinePreferenceConfig) -> torch.Tensor:
    """The baseline: online PPL's exact-KL loss with each of its four terms from its own forward pass."""
    logp_a = actor.log_prob(segments["obs_a"], segments["act_a"])
    logp_b = actor.log_prob(segments["obs_b"], segments["act_b"])
    kl_a = online_kl_steps(actor, segments["obs_a"], segments["label_mean_a"], segments["label_std_a"])
    kl_b = online_kl_steps(actor, segments["obs_b"], segments["label_mean_b"], segments["label_std_b"])
    return ppl_pair_loss(logp_a, logp_b, kl_a, kl_b, segments["y"], config.alpha, config.gamma, config.lookahead,
                         config.contrastive_bias).mean()


def random_segments(batch: int, length: int, obs_dim: int, act_dim: int, generator: torch.Generator) -> dict[str, torch.Tensor]:
    """A minibatch of the shapes :func:`online_pair_loss` reads: ``obs_* [B, H, d]``, ``act_*``, ``label_mean_*``,
    ``label_std_* [B, H, A]``, ``label_* [B, H]``, ``y [B]``."""
    out = {}
    for side in "ab":
        out[f"obs_{side}"] = torch.randn(batch, length, obs_dim, generator=generator)
        out[f"act_{side}"] = torch.rand(batch, length, act_dim, generator=generator) * 1.8 - 0.9
        out[f"label_{side}"] = torch.randn(batch, length, generator=generator)
        out[f"label_mean_{side}"] = torch.randn(batch, length, act_dim, generator=generator)
        out[f"label_std_{side}"] = torch.rand(batch, length, act_dim, generator=generator) + 0.2
    out["y"] = (torch.rand(batch, generator=generator) > 0.5).float()
    return out


def updates_per_second(loss_of, actor: SquashedGaussianActor, batches: list[dict]) -> float:
    """Adam steps per second of ``loss_of(actor, batch)`` over ``batches`` (one warm-up step first)."""
    optimizer = torch.optim.Adam(actor.parameters(), lr=3e-4)

    def step(batch):
        loss = loss_of(actor, batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    step(batches[0])
    started = time.perf_counter()
    for batch in batches:
        step(batch)
    return len(batches) / (time.perf_counter() - started)


def main(argv=None) -> int:
    from labcore.studies.equal_feedback import ONLINE_SCALES

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=1, help="torch threads (a study cell uses one)")
    parser.add_argument("--updates", type=int, default=100, help="Adam steps timed per variant")
    parser.add_argument("--task", default="metaworld/reach-v3")
    parser.add_argument("--out", default=None, help="write the timings here (JSON)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    from labcore.online.common import GoalEnvironments

    config = ONLINE_SCALES["paper"].config_for("ppl", args.task)
    env = GoalEnvironments(args.task, config.max_episode_steps)
    generator = torch.Generator().manual_seed(0)
    batches = [random_segments(config.batch_size, config.segment, env.observation_size, env.action_size, generator)
               for _ in range(args.updates)]
    rates = {}
    for name, loss_of in (("four_passes", lambda a, b: four_pass_loss(a, b, config)),
                          ("one_pass", lambda a, b: online_pair_loss("ppl", a, b, config))):
        torch.manual_seed(0)
        actor = SquashedGaussianActor(env.observation_size, env.action_size, config.hidden, config.log_std_bounds)
        rates[name] = updates_per_second(loss_of, actor, batches)
        print(f"{name:>11}: {rates[name]:.1f} updates/s")
    ratio = rates["one_pass"] / rates["four_passes"]
    print(f"one pass / four passes: {ratio:.2f}x ({config.batch_size} pairs of {config.segment} steps, actor {config.hidden}, "
          f"{args.threads} thread(s))")
    if args.out:
        from labcore.core.atomic import write_json_atomic

        command = (f"python -m labcore.benchmarks.online_pair_loss_speed --threads {args.threads} --updates {args.updates} "
                   f"--task {args.task} --out {args.out}")
        write_json_atomic(args.out, {"task": args.task, "threads": args.threads, "updates": args.updates, "batch_size": config.batch_size,
                                     "segment": config.segment, "hidden": list(config.hidden), "updates_per_s": rates,
                                     "ratio_one_to_four_passes": round(ratio, 3), "command": command})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
