"""Data made from rollouts: Minari datasets with policy labels, preference labels and scripted teachers, the
scripted oracle's regret, segment pools, the policy label as a distribution, and noise calibration.
"""
