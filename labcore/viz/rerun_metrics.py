"""Training curves as Rerun scalar series on an ``epoch`` timeline, saved as an ``.rrd`` file.

    logger = RerunMetricsLogger("runs/dpo.rrd", recording_name="dpo")
    train_preferences(..., on_epoch=[logger]); logger.close()
    # then: rerun runs/dpo.rrd

Each numeric metric ``name`` becomes the entity ``<prefix>/<name>`` with one
``rr.Scalars`` value per epoch. The SDK writes to the file as it goes, so a
viewer opened on the file during training sees the curves grow.
"""

from __future__ import annotations

import math
import os
from pathlib import Path


class RerunMetricsLogger:
    """A ``(epoch, metrics)`` callback that records every finite numeric metric."""

    def __init__(self, path: str | os.PathLike, recording_name: str = "training", prefix: str = "train", application_id: str = "labcore"):
        try:
            import rerun as rr
        except ImportError as err:  # pragma: no cover - rerun-sdk is pinned in environment.txt
            raise ImportError("rerun-sdk is not installed; install the lab's pinned stack with `pip install -r environment.txt`.") from err
        self._rr = rr
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.prefix = prefix
        self.recording = rr.RecordingStream(application_id, recording_id=recording_name)
        self.recording.save(str(self.path))

    def __call__(self, epoch: int, metrics: dict) -> None:
        self.recording.set_time("epoch", sequence=int(epoch))
        for name, value in metrics.items():
            if name == "epoch" or isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                continue
            self.recording.log(f"{self.prefix}/{name}", self._rr.Scalars(float(value)))

    def close(self) -> None:
        self.recording.flush()
        self.recording.disconnect()  # finalises the file (writes its footer)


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
