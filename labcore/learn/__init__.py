"""Offline learning: every preference objective as a pure function on tensors (``objectives``, which knows nothing of
environments), the episode-pair trainer (DPO, DPOP), the segment trainer (CPL, PPL and their ablations), P-IQL, the
reward model with RWR, PPO on a learned reward, and behaviour cloning.
"""
