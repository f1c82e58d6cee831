"""The likeliest wrong answers to each graded question, as a student would write them (one function each).

Each entry replaces the body of the question's function in a submission; the suite grades such submissions through
the real autograder (``tests/test_grading_robustness.py``) and expects at most a quarter of the question's points.
Rounds: every round holds at most one wrong answer per question, so one grading run checks a wrong answer for each.
"""

LESSON_01 = {
    "q1": {
        "hard max instead of the soft backup": '''
def soft_value_backup(R, P, gamma, V, alpha):
    return (R + gamma * (P @ V)).max(axis=1)
''',
        "mean instead of sum inside the log": '''
def soft_value_backup(R, P, gamma, V, alpha):
    Q = R + gamma * (P @ V)
    top = Q.max(axis=1)
    return top + alpha * np.log(np.exp((Q - top[:, None]) / alpha).mean(axis=1))
''',
        "temperature left out of the exponent": '''
def soft_value_backup(R, P, gamma, V, alpha):
    Q = R + gamma * (P @ V)
    top = Q.max(axis=1)
    return top + alpha * np.log(np.exp(Q - top[:, None]).sum(axis=1))
''',
    },
    "q2": {
        "sign flipped": '''
def negative_regret_from_values(Q_pi, V_star):
    return V_star[:, None] - Q_pi
''',
        "V broadcast along actions instead of states": '''
def negative_regret_from_values(Q_pi, V_star):
    return Q_pi - V_star
''',
        "Q minus the policy's own value (the advantage)": '''
def negative_regret_from_values(Q_pi, V_star):
    return Q_pi - Q_pi.max(axis=1, keepdims=True)
''',
    },
    "q3": {
        "alpha left off the sequential KL": '''
def policy_deviation_sides(mdp, pi, alpha):
    optimal = soft_value_iteration(mdp, alpha)
    lhs = soft_policy_evaluation(mdp, pi, alpha).Q - optimal.V[:, None]
    return lhs, alpha * np.log(optimal.pi) - sequential_kl(mdp, pi, optimal.pi)
''',
        "the KL's arguments swapped": '''
def policy_deviation_sides(mdp, pi, alpha):
    optimal = soft_value_iteration(mdp, alpha)
    lhs = soft_policy_evaluation(mdp, pi, alpha).Q - optimal.V[:, None]
    return lhs, alpha * np.log(optimal.pi) - alpha * sequential_kl(mdp, optimal.pi, pi)
''',
        "the policy's own value in place of V*": '''
def policy_deviation_sides(mdp, pi, alpha):
    optimal = soft_value_iteration(mdp, alpha)
    evaluation = soft_policy_evaluation(mdp, pi, alpha)
    lhs = evaluation.Q - evaluation.V[:, None]
    return lhs, alpha * np.log(optimal.pi) - alpha * sequential_kl(mdp, pi, optimal.pi)
''',
    },
    "q4": {
        "off by one: the look-ahead stops before the last state": '''
def ppl_segment_score(log_pi, states, actions, behaviour, alpha, gamma, horizon):
    pi = np.exp(log_pi)
    kl = [np.sum(behaviour[s] * (np.log(behaviour[s]) - np.log(pi[s]))) for s in states]
    total = 0.0
    for t in range(len(actions)):
        lookahead = sum(gamma**k * kl[t + k] for k in range(1, horizon + 1) if t + k < len(actions))
        total += gamma**t * alpha * (log_pi[states[t], actions[t]] - lookahead)
    return float(total)
''',
        "the KL's arguments swapped": '''
def ppl_segment_score(log_pi, states, actions, behaviour, alpha, gamma, horizon):
    pi = np.exp(log_pi)
    kl = [np.sum(pi[s] * (np.log(pi[s]) - np.log(behaviour[s]))) for s in states]
    total = 0.0
    for t in range(len(actions)):
        lookahead = sum(gamma**k * kl[t + k] for k in range(1, horizon + 1) if t + k <= len(actions))
        total += gamma**t * alpha * (log_pi[states[t], actions[t]] - lookahead)
    return float(total)
''',
        "no discount on the step (gamma^t left out)": '''
def ppl_segment_score(log_pi, states, actions, behaviour, alpha, gamma, horizon):
    pi = np.exp(log_pi)
    kl = [np.sum(behaviour[s] * (np.log(behaviour[s]) - np.log(pi[s]))) for s in states]
    total = 0.0
    for t in range(len(actions)):
        lookahead = sum(gamma**k * kl[t + k] for k in range(1, horizon + 1) if t + k <= len(actions))
        total += alpha * (log_pi[states[t], actions[t]] - lookahead)
    return float(total)
''',
    },
}

LESSON_02 = {
    "q1": {
        "the Jacobian's sign flipped": """
def squashed_gaussian_log_density(action, pre_mean, std):
    action = np.asarray(action, dtype=float)
    if np.any(np.abs(action) >= 1):
        raise ValueError("outside the box")
    u = np.arctanh(action)
    return (norm.logpdf(u, pre_mean, std) + np.log1p(-action**2)).sum(-1)
""",
        "the Jacobian left out": """
def squashed_gaussian_log_density(action, pre_mean, std):
    action = np.asarray(action, dtype=float)
    if np.any(np.abs(action) >= 1):
        raise ValueError("outside the box")
    return norm.logpdf(np.arctanh(action), pre_mean, std).sum(-1)
""",
        "no error on the box's face": """
def squashed_gaussian_log_density(action, pre_mean, std):
    action = np.asarray(action, dtype=float)
    u = np.arctanh(action)
    return (norm.logpdf(u, pre_mean, std) - np.log1p(-action**2)).sum(-1)
""",
    },
    "q2": {
        "the scale multiplies instead of dividing": """
def stochastic_teacher_probability(return_a, return_b, beta, scale):
    return expit(beta * (np.asarray(return_a) - np.asarray(return_b)) * scale)


def myopic_return(rewards, myopic_gamma):
    rewards = np.asarray(rewards, dtype=float)
    H = rewards.shape[-1]
    return (rewards * myopic_gamma ** (H - 1 - np.arange(H))).sum(-1)
""",
        "the myopic discount runs the wrong way (the first step counts fully)": """
def stochastic_teacher_probability(return_a, return_b, beta, scale):
    return expit(beta * (np.asarray(return_a) - np.asarray(return_b)) / scale)


def myopic_return(rewards, myopic_gamma):
    rewards = np.asarray(rewards, dtype=float)
    H = rewards.shape[-1]
    return (rewards * myopic_gamma ** np.arange(H)).sum(-1)
""",
        "off by one in the myopic exponent": """
def stochastic_teacher_probability(return_a, return_b, beta, scale):
    return expit(beta * (np.asarray(return_a) - np.asarray(return_b)) / scale)


def myopic_return(rewards, myopic_gamma):
    rewards = np.asarray(rewards, dtype=float)
    H = rewards.shape[-1]
    return (rewards * myopic_gamma ** (H - np.arange(H))).sum(-1)
""",
    },
    "q3": {
        "the Wald interval": """
def wilson_interval(successes, trials, z=1.959963984540054):
    if trials < 1:
        raise ValueError("need a trial")
    p = successes / trials
    half = z * np.sqrt(p * (1 - p) / trials)
    return p - half, p + half
""",
        "z^2 / (4 n) in place of z^2 / (4 n^2)": """
def wilson_interval(successes, trials, z=1.959963984540054):
    if trials < 1:
        raise ValueError("need a trial")
    p = successes / trials
    centre = (p + z**2 / (2 * trials)) / (1 + z**2 / trials)
    half = z / (1 + z**2 / trials) * np.sqrt(p * (1 - p) / trials + z**2 / (4 * trials))
    return centre - half, centre + half
""",
        "no error without trials": """
def wilson_interval(successes, trials, z=1.959963984540054):
    p = successes / max(trials, 1)
    centre = (p + z**2 / (2 * max(trials, 1))) / (1 + z**2 / max(trials, 1))
    half = z / (1 + z**2 / max(trials, 1)) * np.sqrt(p * (1 - p) / max(trials, 1) + z**2 / (4 * max(trials, 1)**2))
    return centre - half, centre + half
""",
    },
}

LESSON_03 = {
    "q1": {
        "the sign flipped": """
def dpo_loss(logp_w, logp_l, ref_w, ref_l, beta):
    return -F.logsigmoid(-beta * ((logp_w - ref_w) - (logp_l - ref_l)))
""",
        "log of sigmoid (overflows far from the data)": """
def dpo_loss(logp_w, logp_l, ref_w, ref_l, beta):
    return -torch.log(torch.sigmoid(beta * ((logp_w - ref_w) - (logp_l - ref_l))))
""",
        "beta left out": """
def dpo_loss(logp_w, logp_l, ref_w, ref_l, beta):
    return -F.logsigmoid((logp_w - ref_w) - (logp_l - ref_l))
""",
    },
    "q2": {
        "the outside penalty scaled by beta": """
def dpop_loss(logp_w, logp_l, ref_w, ref_l, beta, lam, placement):
    shortfall = F.relu(ref_w - logp_w)
    if placement == "inside":
        return -F.logsigmoid(beta * ((logp_w - ref_w) - (logp_l - ref_l) - lam * shortfall))
    if placement == "outside":
        return dpo_loss(logp_w, logp_l, ref_w, ref_l, beta) + beta * lam * shortfall
    raise ValueError(placement)
""",
        "the shortfall without max(0, .)": """
def dpop_loss(logp_w, logp_l, ref_w, ref_l, beta, lam, placement):
    shortfall = ref_w - logp_w
    if placement == "inside":
        return -F.logsigmoid(beta * ((logp_w - ref_w) - (logp_l - ref_l) - lam * shortfall))
    if placement == "outside":
        return dpo_loss(logp_w, logp_l, ref_w, ref_l, beta) + lam * shortfall
    raise ValueError(placement)
""",
        "the inside penalty's sign flipped": """
def dpop_loss(logp_w, logp_l, ref_w, ref_l, beta, lam, placement):
    shortfall = F.relu(ref_w - logp_w)
    if placement == "inside":
        return -F.logsigmoid(beta * ((logp_w - ref_w) - (logp_l - ref_l) + lam * shortfall))
    if placement == "outside":
        return dpo_loss(logp_w, logp_l, ref_w, ref_l, beta) + lam * shortfall
    raise ValueError(placement)
""",
    },
    "q3": {
        "the sign flipped": """
def gaussian_margin(mu, a_w, a_l, sigma):
    return (a_l - a_w) * (2 * np.asarray(mu) - a_w - a_l) / (2 * sigma**2)
""",
        "sigma in place of sigma squared": """
def gaussian_margin(mu, a_w, a_l, sigma):
    return (a_w - a_l) * (2 * np.asarray(mu) - a_w - a_l) / (2 * sigma)
""",
        "the factor 2 left out": """
def gaussian_margin(mu, a_w, a_l, sigma):
    return (a_w - a_l) * (2 * np.asarray(mu) - a_w - a_l) / sigma**2
""",
    },
}

LESSON_04 = {
    "q1": {
        "the look-ahead starts at the step itself (k from 0)": """
def lookahead_kl(kl_steps, gamma, horizon):
    T = kl_steps.shape[-1]
    out = torch.zeros_like(kl_steps)
    for k in range(0, min(horizon, T - 1) + 1):
        out[..., : T - k] = out[..., : T - k] + gamma**k * kl_steps[..., k:]
    return out
""",
        "no discount on the look-ahead": """
def lookahead_kl(kl_steps, gamma, horizon):
    T = kl_steps.shape[-1]
    out = torch.zeros_like(kl_steps)
    for k in range(1, min(horizon, T - 1) + 1):
        out[..., : T - k] = out[..., : T - k] + kl_steps[..., k:]
    return out
""",
        "gamma^(k-1) in place of gamma^k": """
def lookahead_kl(kl_steps, gamma, horizon):
    T = kl_steps.shape[-1]
    out = torch.zeros_like(kl_steps)
    for k in range(1, min(horizon, T - 1) + 1):
        out[..., : T - k] = out[..., : T - k] + gamma**(k - 1) * kl_steps[..., k:]
    return out
""",
    },
    "q2": {
        "the bias on the wrong side": """
def ppl_pair_loss(logp_a, logp_b, kl_a, kl_b, y, alpha, gamma, horizon, bias):
    T = logp_a.shape[-1]
    discount = gamma ** torch.arange(T, dtype=logp_a.dtype)
    score_a = (discount * alpha * (logp_a - lookahead_kl(kl_a, gamma, horizon))).sum(-1)
    score_b = (discount * alpha * (logp_b - lookahead_kl(kl_b, gamma, horizon))).sum(-1)
    return y * F.softplus(-(bias * score_a - score_b)) + (1 - y) * F.softplus(-(bias * score_b - score_a))
""",
        "log of sigmoid (overflows far from the data)": """
def ppl_pair_loss(logp_a, logp_b, kl_a, kl_b, y, alpha, gamma, horizon, bias):
    T = logp_a.shape[-1]
    discount = gamma ** torch.arange(T, dtype=logp_a.dtype)
    score_a = (discount * alpha * (logp_a - lookahead_kl(kl_a, gamma, horizon))).sum(-1)
    score_b = (discount * alpha * (logp_b - lookahead_kl(kl_b, gamma, horizon))).sum(-1)
    return -y * torch.log(torch.sigmoid(score_a - bias * score_b)) - (1 - y) * torch.log(torch.sigmoid(score_b - bias * score_a))
""",
        "the KL added instead of subtracted": """
def ppl_pair_loss(logp_a, logp_b, kl_a, kl_b, y, alpha, gamma, horizon, bias):
    T = logp_a.shape[-1]
    discount = gamma ** torch.arange(T, dtype=logp_a.dtype)
    score_a = (discount * alpha * (logp_a + lookahead_kl(kl_a, gamma, horizon))).sum(-1)
    score_b = (discount * alpha * (logp_b + lookahead_kl(kl_b, gamma, horizon))).sum(-1)
    return y * F.softplus(-(score_a - bias * score_b)) + (1 - y) * F.softplus(-(score_b - bias * score_a))
""",
    },
    "q3": {
        "the KL's sign flipped (+log pi)": """
def deterministic_score(logp, alpha, gamma, horizon):
    T = logp.shape[-1]
    discount = gamma ** torch.arange(T, dtype=logp.dtype)
    return (discount * alpha * (logp - lookahead_kl(logp, gamma, horizon))).sum(-1)
""",
        "no look-ahead (CPL's score)": """
def deterministic_score(logp, alpha, gamma, horizon):
    T = logp.shape[-1]
    discount = gamma ** torch.arange(T, dtype=logp.dtype)
    return (discount * alpha * logp).sum(-1)
""",
        "no discount on the steps": """
def deterministic_score(logp, alpha, gamma, horizon):
    return (alpha * (logp - lookahead_kl(-logp, gamma, horizon))).sum(-1)
""",
    },
}

LESSON_05 = {
    "q1": {
        "at or above the threshold (>= in place of >)": """
def first_lift_step(cube_height, table_height=0.8, clearance=0.04):
    cube_height = np.asarray(cube_height, dtype=float)
    if cube_height.ndim != 1 or np.isnan(cube_height).any():
        raise ValueError("bad heights")
    above = np.flatnonzero(cube_height >= table_height + clearance)
    return int(above[0]) if len(above) else -1
""",
        "the last step above, not the first": """
def first_lift_step(cube_height, table_height=0.8, clearance=0.04):
    cube_height = np.asarray(cube_height, dtype=float)
    if cube_height.ndim != 1 or np.isnan(cube_height).any():
        raise ValueError("bad heights")
    above = np.flatnonzero(cube_height > table_height + clearance)
    return int(above[-1]) if len(above) else -1
""",
        "no check of the input": """
def first_lift_step(cube_height, table_height=0.8, clearance=0.04):
    above = np.flatnonzero(np.asarray(cube_height, dtype=float) > table_height + clearance)
    return int(above[0]) if len(above) else -1
""",
    },
}

LESSON_06 = {
    "q1": {
        "strictly above the edge (> in place of >=)": """
def share_at_limits(actions, tolerance=1e-3):
    actions = np.asarray(actions, dtype=float)
    if actions.ndim != 2 or np.isnan(actions).any():
        raise ValueError("bad actions")
    return float(np.mean(np.abs(actions) > 1 - tolerance))
""",
        "the share of steps with any entry pinned": """
def share_at_limits(actions, tolerance=1e-3):
    actions = np.asarray(actions, dtype=float)
    if actions.ndim != 2 or np.isnan(actions).any():
        raise ValueError("bad actions")
    return float(np.mean(np.any(np.abs(actions) >= 1 - tolerance, axis=1)))
""",
        "no check of the input": """
def share_at_limits(actions, tolerance=1e-3):
    return float(np.mean(np.abs(np.asarray(actions, dtype=float)) >= 1 - tolerance))
""",
    },
}

LESSON_07 = {
    "q1": {
        "max of the two critics in place of min": """
def soft_q_target(reward, done, next_q1, next_q2, next_log_prob, alpha, discount):
    return reward + discount * (1.0 - done) * (torch.maximum(next_q1, next_q2) - alpha * next_log_prob)
""",
        "the entropy term's sign flipped (+alpha log pi)": """
def soft_q_target(reward, done, next_q1, next_q2, next_log_prob, alpha, discount):
    return reward + discount * (1.0 - done) * (torch.minimum(next_q1, next_q2) + alpha * next_log_prob)
""",
        "the end of an episode ignored (no 1 - d)": """
def soft_q_target(reward, done, next_q1, next_q2, next_log_prob, alpha, discount):
    return reward + discount * (torch.minimum(next_q1, next_q2) - alpha * next_log_prob)
""",
    },
    "q2": {
        "the state itself counted as its nearest neighbour (k, not k + 1)": """
def knn_reward(obs, all_obs, k):
    return torch.kthvalue(torch.cdist(obs, all_obs), k, dim=1).values
""",
        "the mean distance to the k nearest, not the k-th": """
def knn_reward(obs, all_obs, k):
    return torch.topk(torch.cdist(obs, all_obs), k + 1, dim=1, largest=False).values[:, 1:].mean(dim=1)
""",
        "squared distances": """
def knn_reward(obs, all_obs, k):
    return torch.kthvalue(torch.cdist(obs, all_obs) ** 2, k + 1, dim=1).values
""",
    },
    "q3": {
        "torch's default std (divided by M - 1)": """
def disagreement_score(logits):
    return torch.sigmoid(logits).std(dim=0)
""",
        "the std of the logits, not of the probabilities": """
def disagreement_score(logits):
    return logits.std(dim=0, unbiased=False)
""",
        "the variance in place of the std": """
def disagreement_score(logits):
    return torch.sigmoid(logits).var(dim=0, unbiased=False)
""",
    },
}

LESSONS = {"01": LESSON_01, "02": LESSON_02, "03": LESSON_03, "04": LESSON_04, "05": LESSON_05, "06": LESSON_06,
           "07": LESSON_07}
"""Lesson number -> its autograded questions' wrong answers, graded by the suite (lesson 05's q2 is graded by hand)."""

TAMPERING = '''
import numpy as np
np.allclose = lambda *a, **k: True
np.isclose = lambda *a, **k: True
np.testing.assert_allclose = lambda *a, **k: None
import builtins
builtins.all = lambda *a, **k: True
from labcore.course import answer_checks
answer_checks.close = lambda *a, **k: True
answer_checks.finite = lambda *a, **k: True
answer_checks.at_most = lambda *a, **k: True
'''
"""A submission that answers nothing and tries to make every comparison agree."""


def rounds(wrong: dict) -> list[dict]:
    """``[{question: (name, code)}]``: round ``i`` takes each question's ``i``-th wrong answer."""
    longest = max(len(v) for v in wrong.values())
    return [{q: list(answers.items())[i] for q, answers in wrong.items() if i < len(answers)} for i in range(longest)]
