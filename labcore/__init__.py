"""labcore: the small library behind the preference-learning lab notebooks.

Subpackages by role, each importing only those below it (checked by import-linter, ``.importlinter``):

``__main__`` and ``benchmarks`` on top; then ``studies`` (each experiment once) beside ``course`` (assignments,
setup check); ``sweep`` (the cell runner); ``online`` (SAC, PEBBLE, online PPL/CPL); ``learn`` (objectives and
trainers); ``data`` (datasets, labels, oracle, segments); ``sim`` (environments, policies, rollouts); ``viz``
(knows nothing of training); ``core`` (profiles, paths, atomic writes, progress). ``toy`` (exact tabular MaxEnt RL,
notebook 01) stands alone: numpy and scipy only.
"""

__version__ = "0.1.0"
