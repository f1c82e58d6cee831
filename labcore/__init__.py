"""labcore: the small library behind the preference-learning lab notebooks.

Each module has one job; labcore/README.md's architecture table lists them and the
direction of their dependencies. In short: ``profiles`` (the ``LAB_PROFILE``
switch) and ``toy`` (exact tabular MaxEnt RL, notebook 01) stand alone;
``envs`` -> ``policies`` -> ``rollouts`` -> ``datasets`` / ``labels`` hold the
simulator side (notebook 02); ``objectives`` knows only tensors; ``models``,
``bc``, ``training`` and ``rlhf`` train policies; ``calibration``, ``survey``
and ``reproduce`` run whole experiments (notebook 03); ``oracle``,
``segment_data``, ``segment_training``, ``piql`` and ``policy_label_study``
are the PPL-versus-CPL study (notebook 04); ``__main__`` is the command line.
"""

__version__ = "0.1.0"
