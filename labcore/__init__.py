"""labcore: the small library behind the preference-learning lab notebooks.

Modules (dependencies point downwards only):

- ``labcore.profiles``: the ``LAB_PROFILE`` switch (smoke / lab / paper).
- ``labcore.toy``: exact tabular MaxEnt RL and the toy experiments of notebook 01
  (numpy and scipy only; knows nothing of simulators, torch or plotting).
"""

__version__ = "0.1.0"
