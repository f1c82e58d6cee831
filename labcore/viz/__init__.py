"""Visualisation: Rerun recordings of training curves (rollout scenes come with the visualisation issue).

Knows nothing of training: a logger is a callback that receives ``(epoch, metrics)``.
"""
