"""The simulator side: environments by id, exact state restore and the reset cache, behaviour policies with exact
densities, the Gaussian policy class, rollouts and evaluation, episodes on disk, and replays of stored episodes for
the viewers. Knows nothing of datasets, labels or training.
"""
