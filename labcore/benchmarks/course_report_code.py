"""Faithful copies of the course report's code, the baselines the lab's benchmarks measure against.

The course report's public code (``fozziejonathan/cs234-finalproject``,
``train_bc.py``, ``train_dpo.py``, ``evaluate.py``) is copied here as it runs,
line for line where it matters for speed: its policy module, its evaluation
loop and the inner loop of its DPO epoch. Printing, checkpointing and file
handling are left out; nothing that costs time per step or per pair is. The
lab does not use this code for anything but timing it.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


class CourseReportPolicy(nn.Module):
    """The course report's ``GaussianPolicy`` (``train_bc.py``): trunk, mean head, learned log std."""

    def __init__(self, obs_dim: int = 39, act_dim: int = 4, hidden_dim: int = 256):
        super().__init__()
        self.trunk = nn.Sequential(nn.Linear(obs_dim, hidden_dim), nn.LayerNorm(hidden_dim), nn.ReLU(),
                                   nn.Linear(hidden_dim, hidden_dim), nn.LayerNorm(hidden_dim), nn.ReLU())
        self.mu_head = nn.Linear(hidden_dim, act_dim)
        self.log_std = nn.Parameter(torch.full((act_dim,), -1.0))

    def forward(self, obs):
        mu = self.mu_head(self.trunk(obs))
        return mu, self.log_std.exp().expand_as(mu)

    def get_action(self, obs_t: torch.Tensor, deterministic: bool = True) -> np.ndarray:
        with torch.no_grad():
            mu, std = self.forward(obs_t)
            action = mu if deterministic else torch.distributions.Normal(mu, std).sample()
        return action.squeeze(0).cpu().numpy()

    @staticmethod
    def from_lab(policy) -> "CourseReportPolicy":
        """The same weights in the course report's module layout (the two architectures are the same network)."""
        copy = CourseReportPolicy(policy.config.obs_dim, policy.config.act_dim, policy.config.hidden[0])
        net = policy.mean_net
        layers = {"trunk.0": net[0], "trunk.1": net[1], "trunk.3": net[3], "trunk.4": net[4], "mu_head": net[6]}
        state = {f"{name}.{k}": v for name, module in layers.items() for k, v in module.state_dict().items()}
        state["log_std"] = policy.log_std.detach().clone()
        copy.load_state_dict(state)
        return copy.eval()


def course_report_evaluation(task: str, policy: CourseReportPolicy, n_episodes_per_seed: int, seeds: list[int], max_steps: int) -> int:
    """``evaluate_single_seed`` and its caller, as the course report wrote them (printing left out); returns steps."""
    import metaworld

    obs_mean, obs_std = np.zeros(39, np.float32), np.ones(39, np.float32)  # its ObsNormalizer, fitted: the identity here
    steps = 0
    for seed in seeds:
        mt1 = metaworld.MT1(task, seed=seed)
        env = mt1.train_classes[task]()
        tasks = mt1.train_tasks
        np.random.seed(seed)
        with torch.no_grad():
            for i in range(n_episodes_per_seed):
                env.set_task(tasks[i % len(tasks)])
                obs, _ = env.reset()
                success = False
                for _ in range(max_steps):
                    obs_n = (obs.astype(np.float32) - obs_mean) / obs_std
                    obs_t = torch.FloatTensor(obs_n).unsqueeze(0)
                    action = policy.get_action(obs_t, deterministic=True)
                    action = np.clip(action, env.action_space.low, env.action_space.high)
                    obs, r, terminated, truncated, info = env.step(action)
                    steps += 1
                    if info.get("success", 0.0):
                        success = True
                    if terminated or truncated:
                        break
    return steps


def course_report_traj_log_prob(policy: CourseReportPolicy, obs_seq: torch.Tensor, act_seq: torch.Tensor) -> torch.Tensor:
    """``GaussianPolicy.traj_log_prob``: the per-step mean of ``Normal(mu, std).log_prob(a).sum(-1)`` (argument validation on)."""
    mu, std = policy.forward(obs_seq)
    step_lp = torch.distributions.Normal(mu, std).log_prob(act_seq).sum(dim=-1)
    return step_lp.sum() / float(obs_seq.shape[0])


def course_report_dpo_loss(policy, ref_policy, obs_w, act_w, obs_l, act_l, beta: float, dpop_lambda: float = 0.0):
    """``train_dpo.dpo_loss``: four log-probability passes and four ``.item()`` calls per pair."""
    log_pi_w = course_report_traj_log_prob(policy, obs_w, act_w)
    log_pi_l = course_report_traj_log_prob(policy, obs_l, act_l)
    with torch.no_grad():
        log_ref_w = course_report_traj_log_prob(ref_policy, obs_w, act_w)
        log_ref_l = course_report_traj_log_prob(ref_policy, obs_l, act_l)
    rw = beta * (log_pi_w - log_ref_w)
    rl = beta * (log_pi_l - log_ref_l)
    loss = -F.logsigmoid(rw - rl)
    if dpop_lambda > 0.0:
        loss = loss + dpop_lambda * torch.clamp(log_ref_w - log_pi_w, min=0.0)
    acc = float((rw > rl).item())
    return loss, {"reward_w": rw.item(), "reward_l": rl.item(), "margin": (rw - rl).item(), "accuracy": acc}


def course_report_dpo_epoch(policy, ref_policy, optimizer, train_hard: list[dict], obs_mean: np.ndarray, obs_std: np.ndarray,
                            beta: float = 0.01, batch_size: int = 32, rng: np.random.RandomState | None = None) -> float:
    """One epoch of ``train_dpo.train_dpo``'s training loop (its per-epoch diagnostics, validation and evaluation left
    out): shuffle, then per minibatch of 32 pairs a Python loop over the pairs, each converted from numpy and
    normalised on its own; backward, clipping, the gradient norm read out with ``.item()``, Adam."""
    policy.train()
    (rng or np.random).shuffle(train_hard)
    epoch_loss = 0.0
    for start in range(0, len(train_hard), batch_size):
        batch = train_hard[start:start + batch_size]
        batch_loss, batch_acc = 0.0, 0.0
        for pair in batch:
            obs_w = torch.FloatTensor((pair["chosen"]["observations"].astype(np.float32) - obs_mean) / obs_std)
            act_w = torch.FloatTensor(pair["chosen"]["actions"].astype(np.float32))
            obs_l = torch.FloatTensor((pair["rejected"]["observations"].astype(np.float32) - obs_mean) / obs_std)
            act_l = torch.FloatTensor(pair["rejected"]["actions"].astype(np.float32))
            loss, m = course_report_dpo_loss(policy, ref_policy, obs_w, act_w, obs_l, act_l, beta)
            batch_loss += loss
            batch_acc += m["accuracy"]
        batch_loss = batch_loss / len(batch)
        optimizer.zero_grad()
        batch_loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        _total_grad_norm = sum(p.grad.norm().item() ** 2 for p in policy.parameters() if p.grad is not None) ** 0.5
        optimizer.step()
        epoch_loss += batch_loss.item()
    return epoch_loss
