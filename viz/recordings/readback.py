"""Read composim recordings back into NumPy (for tests and for auditing a recording).

    rec = RecordingData("trial.rrd")
    steps, risk = rec.scalars("/risk/independence")          # steps int64, risk float64
    steps, pos = rec.points("/world/obstacle", "Boxes2D:centers")   # (n, 2) float32
    rec.properties["trial"]["seed"]

Entity paths read back with a leading '/'. Components are named `Archetype:field`.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import rerun as rr

ROW_ID = "rerun.controls.RowId"


def _to_numpy(arr):
    """Arrow inner array -> NumPy: fixed_size_list<f, k> -> (n, k); list<...> -> list."""
    if pa.types.is_fixed_size_list(arr.type):
        flat = arr.flatten().to_numpy(zero_copy_only=False)
        return flat.reshape(len(arr), arr.type.list_size)
    if pa.types.is_list(arr.type):
        return [_to_numpy(x.values) for x in arr]
    return arr.to_numpy(zero_copy_only=False)


class RecordingData:
    """Every chunk of the recording store of an .rrd file, loaded once."""

    def __init__(self, path: Path | str):
        reader = rr.chunk.RrdReader(str(path))
        self.recordings = reader.recordings()
        self.blueprints = reader.blueprints()
        self._batches: dict[str, list[tuple[bool, pa.RecordBatch]]] = defaultdict(list)
        for chunk in reader.stream():
            self._batches[chunk.entity_path].append((chunk.is_static, chunk.to_record_batch()))

    @property
    def entities(self) -> set[str]:
        """Entity paths holding data (recording properties excluded)."""
        return {e for e in self._batches if not e.startswith("/__properties")}

    def is_static(self, entity: str) -> bool:
        """Whether every chunk of `entity` is static."""
        return all(static for static, _ in self._batches[entity])

    def components(self, entity: str) -> set[str]:
        return {
            name
            for _, rb in self._batches[entity]
            for name in rb.schema.names
            if ":" in name and name != ROW_ID
        }

    def column(self, entity: str, component: str, timeline: str = "step"):
        """(times int64 [sorted], one NumPy value per row) of a temporal component.

        Durations read back in nanoseconds.
        """
        times, rows = [], []
        for static, rb in self._batches.get(entity, []):
            if static or timeline not in rb.schema.names or component not in rb.schema.names:
                continue
            t = rb.column(timeline).cast(pa.int64()).to_numpy()
            col = rb.column(component)
            for r in range(rb.num_rows):
                v = col[r].values
                if v is None:
                    continue
                times.append(int(t[r]))
                rows.append(_to_numpy(v))
        order = np.argsort(np.asarray(times, dtype=np.int64), kind="stable")
        return np.asarray(times, dtype=np.int64)[order], [rows[i] for i in order]

    def static(self, entity: str, component: str):
        """The value of a static component (the last static row wins), or None."""
        value = None
        for static, rb in self._batches.get(entity, []):
            if static and component in rb.schema.names and rb.num_rows:
                v = rb.column(component)[rb.num_rows - 1].values
                if v is not None:
                    value = _to_numpy(v)
        return value

    def scalars(self, entity: str, timeline: str = "step"):
        """(times, values) of a Scalars entity with one scalar per row."""
        t, rows = self.column(entity, "Scalars:scalars", timeline)
        return t, np.concatenate(rows) if rows else np.array([])

    def points(self, entity: str, component: str = "Points2D:positions", timeline="step"):
        """(times, (n, 2) positions) of an entity with one 2D position per row."""
        t, rows = self.column(entity, component, timeline)
        return t, np.concatenate(rows) if rows else np.zeros((0, 2), dtype=np.float32)

    def texts(self, entity: str, timeline: str = "step"):
        """(times, strings) of a TextLog entity."""
        t, rows = self.column(entity, "TextLog:text", timeline)
        return t, [str(r[0]) for r in rows]

    @property
    def properties(self) -> dict[str, dict]:
        """Recording properties: {name: {key: value}} ('' for RecordingInfo)."""
        out: dict[str, dict] = defaultdict(dict)
        for entity, batches in self._batches.items():
            if not entity.startswith("/__properties"):
                continue
            name = entity.removeprefix("/__properties").lstrip("/")
            for _, rb in batches:
                for key in rb.schema.names:
                    if key == ROW_ID or not rb.num_rows:
                        continue
                    v = rb.column(key)[rb.num_rows - 1].as_py()
                    out[name][key] = v[0] if isinstance(v, list) and len(v) == 1 else v
        return dict(out)
