"""Training curves as Rerun scalar series on an ``epoch`` timeline, saved as an ``.rrd`` file and optionally streamed live.

    logger = RerunMetricsLogger("runs/dpo.rrd", recording_name="dpo", last_epoch=20, live=live_viewer())
    train_preferences(..., on_epoch=[logger]); logger.close()
    # then: rerun runs/dpo.rrd

Each numeric metric ``name`` becomes the entity ``<prefix>/<name>`` with one
``rr.Scalars`` value per epoch. The file is written beside its final name and
moved into place by :meth:`RerunMetricsLogger.close` (an interrupted run leaves
no half-written recording); a live viewer (``live=``, see
:func:`labcore.viz.notebook.live_viewer`) receives the same stream after every
epoch, so its curves grow while the cell runs.

The blueprint gives each kind of metric its own plot (:data:`METRIC_PLOTS`:
log-probabilities of -50 never share an axis with accuracies in [0, 1]) and,
when the last epoch is known, fixes the epoch axis to the whole run, so a
growing curve is seen to grow instead of being stretched across the plot.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

METRIC_PLOTS = {
    "log-probabilities": ("logp",),
    "accuracy and success": ("accuracy", "success"),
    "returns": ("return", "reward"),
    "loss": ("loss",),
    "actions": ("action",),
    "teacher queries": ("queries",),
}
"""Plot title -> substrings of the metric names it shows; a metric matching none gets a plot of its own."""


def metric_plot(name: str) -> str:
    """The title of the plot that shows metric ``name`` (first match in :data:`METRIC_PLOTS`)."""
    for title, keys in METRIC_PLOTS.items():
        if any(key in name for key in keys):
            return title
    return name


def metrics_blueprint(prefix: str, names: list[str], last_epoch: int | None = None):
    """One time-series view per plot of :func:`metric_plot`, on the ``epoch`` axis (``0 .. last_epoch`` when given)."""
    import rerun.blueprint as rrb

    plots: dict[str, list[str]] = {}
    for name in names:
        plots.setdefault(metric_plot(name), []).append(f"/{prefix}/{name}")
    axis = None
    if last_epoch is not None:
        axis = rrb.TimeAxis(view_range=rrb.TimeRange(start=rrb.TimeRangeBoundary.absolute(seq=0),
                                                     end=rrb.TimeRangeBoundary.absolute(seq=max(int(last_epoch), 1))))
    return rrb.Blueprint(rrb.Grid(*[rrb.TimeSeriesView(origin="/", contents=contents, name=title, axis_x=axis)
                                    for title, contents in plots.items()]), collapse_panels=True)


class RerunMetricsLogger:
    """A ``(epoch, metrics)`` callback that records every finite numeric metric."""

    def __init__(self, path: str | os.PathLike, recording_name: str = "training", prefix: str = "train", application_id: str = "labcore-training",
                 last_epoch: int | None = None, live=None, names: list[str] | None = None):
        """``last_epoch``: the number of the run's last epoch (fixes the plots' epoch axis); ``live``: a viewer to stream to;
        ``names``: every metric that will be logged, when the first call does not carry them all (several runs
        streaming into one recording): the plots are laid out for all of them from the start.

        A viewer keeps one blueprint per application id: training curves and robot scenes have their own
        (``labcore-training`` here, ``labcore-rollouts`` for :func:`labcore.sim.replay.record_rollouts`), so streaming both
        into one viewer lays each out its own way."""
        from labcore.viz import rerun_scene as rs

        self._rr = rs.rerun_module()
        self._rs = rs
        self.path = Path(path)
        self.prefix = prefix
        self.last_epoch = last_epoch
        self.recording = rs.new_recording(self.path, recording_name, application_id, live=live)
        self._names: list[str] | None = None
        if names is not None:
            self._names = list(names)
            self.recording.send_blueprint(metrics_blueprint(self.prefix, self._names, self.last_epoch))

    def __call__(self, epoch: int, metrics: dict) -> None:
        names = [name for name, value in metrics.items()
                 if name != "epoch" and not isinstance(value, bool) and isinstance(value, (int, float))]
        if self._names is None:
            # the first epoch names the metrics: now the plots can be laid out
            self._names = names
            self.recording.send_blueprint(metrics_blueprint(self.prefix, names, self.last_epoch))
        self.recording.set_time("epoch", sequence=int(epoch))
        for name in names:
            if math.isfinite(metrics[name]):
                self.recording.log(f"{self.prefix}/{name}", self._rr.Scalars(float(metrics[name])))
        self._rs.push_live(self.recording)

    def close(self, keep: bool = True) -> None:
        """Finalise the file (it gets its footer) and move it into place; ``keep=False`` deletes it."""
        self._rs.close_recording(self.recording, keep=keep)


def read_scalar_series(path: str | os.PathLike) -> dict[str, list[tuple[int, float]]]:
    """Read the ``(epoch, value)`` series back from a recording (``rerun.chunk.RrdReader``)."""
    from rerun.chunk import RrdReader

    series: dict[str, list[tuple[int, float]]] = {}
    for chunk in RrdReader(str(path)).store().stream().to_chunks():
        if "epoch" not in chunk.timeline_names:
            continue
        batch = chunk.to_record_batch()
        epochs = batch.column("epoch").to_pylist()
        values = batch.column([n for n in batch.schema.names if n.endswith("scalars")][0]).to_pylist()
        series.setdefault(chunk.entity_path.lstrip("/"), []).extend((int(e), float(v[0])) for e, v in zip(epochs, values))
    return {name: sorted(points) for name, points in series.items()}
