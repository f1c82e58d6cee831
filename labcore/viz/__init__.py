"""Visualisation; knows nothing of training.

* :mod:`~labcore.viz.rerun_metrics` - training curves as Rerun series (a ``(epoch, metrics)`` callback), saved and optionally streamed live.
* :mod:`~labcore.viz.mujoco_geometry` - what MuJoCo draws (visual geoms, colours, body poses), as arrays.
* :mod:`~labcore.viz.rerun_scene` - MuJoCo scenes, rollouts and per-step series in Rerun.
* :mod:`~labcore.viz.meshcat_scene` - the same scenes animated in Meshcat, exported as offline HTML.
* :mod:`~labcore.viz.notebook` - the viewers inline in JupyterLab, a live one that cells stream to (or a pointer to the file when headless).
"""
