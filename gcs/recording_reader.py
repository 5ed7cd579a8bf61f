"""Reading a mission's rerun recording (``mission.rrd``) back: every entity's rows by mission
time, through rerun's own reader (the tests, and anyone checking a run without the viewer).

    entities = read_recording("logs/default-.../mission.rrd")
    entities["/cost/J"].scalars()[-1]     # the final running cost, eq. (29)
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gcs.blueprint import TIMELINE


@dataclass
class EntityData:
    """What a recording holds for one entity: ``times_s`` (R,) mission times of its temporal
    rows, ``columns`` name -> R values (``"Scalars:scalars"``, ``"Points2D:positions"``, ...,
    each value a list as rerun stores it), and ``static`` name -> value for static data."""

    times_s: np.ndarray
    columns: dict[str, list]
    static: dict[str, Any]

    def scalars(self) -> np.ndarray:
        """(R,) the ``Scalars`` values (the first of each row)."""
        return np.array([row[0] if row else math.nan for row in self.columns.get("Scalars:scalars", [])], dtype=float)

    def last(self, column: str) -> Any:
        values = self.columns.get(column) or []
        return values[-1] if values else None


def read_recording(path: str | Path) -> dict[str, EntityData]:
    """Read the (first) recording of an ``.rrd`` file: entity path (``"/distance/vehicle_1"``)
    -> :class:`EntityData`, rows sorted by mission time.  Uses rerun's own reader
    (``rerun.chunk.RrdReader``); a file without a footer (a killed writer) is read by scanning."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*no footer.*")
        reader = RrdReader(str(path))
        chunks = list(reader.stream())
    raw: dict[str, dict[str, Any]] = {}
    for chunk in chunks:
        batch = chunk.to_record_batch()
        entity = raw.setdefault(chunk.entity_path, {"times": [], "columns": {}, "static": {}})
        data_columns = [f.name for f in batch.schema
                        if f.metadata and f.metadata.get(b"rerun:kind") == b"data"]
        if TIMELINE in batch.schema.names:
            times = batch.column(TIMELINE).cast(pa.int64()).to_numpy(zero_copy_only=False) / 1e9
            start = len(entity["times"])
            entity["times"].extend(times.tolist())
            for name in data_columns:
                column = entity["columns"].setdefault(name, [None] * start)
                column.extend(batch.column(name).to_pylist())
            for name, column in entity["columns"].items():
                if len(column) < len(entity["times"]):
                    column.extend([None] * (len(entity["times"]) - len(column)))
        elif chunk.is_static:
            for name in data_columns:
                values = batch.column(name).to_pylist()
                if values:
                    entity["static"][name] = values[-1]
    result = {}
    for path_, entity in raw.items():
        times = np.asarray(entity["times"], dtype=float)
        order = np.argsort(times, kind="stable")
        columns = {name: [values[i] for i in order] for name, values in entity["columns"].items()}
        result[path_] = EntityData(times_s=times[order], columns=columns, static=entity["static"])
    return result
