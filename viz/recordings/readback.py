"""Read composim recordings back into NumPy (for tests and for auditing a recording).

    rec = RecordingData("trial.rrd")
    steps, risk = rec.scalars("/risk/independence")          # steps int64, risk float64
    steps, pos = rec.points("/world/obstacle", "Boxes2D:centers")   # (n, 2) float32
    rec.properties["trial"]["seed"]
    BlueprintLayout("trial.rrd").views                    # the stored default layout

Entity paths read back with a leading '/'. Components are named `Archetype:field`.
"""

from __future__ import annotations

import uuid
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
        """Names of the entity's data columns (`Archetype:field`, or a bare AnyValues name)."""
        return {
            field.name
            for _, rb in self._batches[entity]
            for field in rb.schema
            if (field.metadata or {}).get(b"rerun:kind") == b"data"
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


class BlueprintLayout:
    """The default blueprint stored in an .rrd file: its views and containers.

    Attributes:
        views: path -> {"class", "name", "origin", "queries", "properties"}; properties
            maps a view property (VisualBounds2D, ScalarAxis, ...) to its components.
        containers: path -> {"kind", "contents", "active_tab", "name"}.
        root: Path of the root container.
    """

    def __init__(self, path: Path | str):
        reader = rr.chunk.RrdReader(str(path))
        rows: dict[str, dict] = defaultdict(dict)
        for store in reader.blueprints():
            for chunk in reader.stream(store=store):
                rb = chunk.to_record_batch()
                for name in rb.schema.names:
                    if ":" in name and name != ROW_ID and rb.num_rows:
                        rows[chunk.entity_path][name] = rb.column(name)[rb.num_rows - 1].as_py()
        self.views, self.containers, self.root = {}, {}, None
        for entity, values in rows.items():
            if "ViewBlueprint:class_identifier" in values:
                self.views[entity] = {
                    "class": values["ViewBlueprint:class_identifier"][0],
                    "name": (values.get("ViewBlueprint:display_name") or [None])[0],
                    "origin": (values.get("ViewBlueprint:space_origin") or ["/"])[0],
                    "queries": rows.get(f"{entity}/ViewContents", {}).get("ViewContents:query", []),
                    "properties": {
                        sub.rsplit("/", 1)[1]: v
                        for sub, v in rows.items()
                        if sub.startswith(f"{entity}/") and not sub.endswith("/ViewContents")
                    },
                }
            elif "ContainerBlueprint:container_kind" in values:
                self.containers[entity] = {
                    "kind": values["ContainerBlueprint:container_kind"][0],
                    "contents": ["/" + c for c in values.get("ContainerBlueprint:contents") or []],
                    "active_tab": (values.get("ContainerBlueprint:active_tab") or [None])[0],
                    "name": (values.get("ContainerBlueprint:display_name") or [None])[0],
                }
        root_id = rows.get("/viewport", {}).get("ViewportBlueprint:root_container")
        if root_id:
            self.root = f"/container/{uuid.UUID(bytes=bytes(root_id[0]))}"

    def default_tab(self) -> dict | None:
        """The view or container a Tabs root opens on (None when the root is not tabs)."""
        root = self.containers.get(self.root or "")
        if root is None or not root["active_tab"]:
            return None
        path = "/" + root["active_tab"]
        return self.views.get(path) or self.containers.get(path)


def rule_matches(rule: str, origin: str, entity: str) -> bool:
    """Whether one entity-filter rule (`+ $origin/**`, `- /a/b`, `/a/**`) matches `entity`.

    Rerun's filters take an exact path or a path ending in `/**` (the entity and every
    descendant); nothing else is a wildcard.
    """
    expr = rule.strip()
    if expr[:1] in "+-":
        expr = expr[1:].strip()
    origin = "" if origin == "/" else origin.rstrip("/")
    expr = expr.replace("$origin", origin) or "/"
    if expr.endswith("/**"):
        base = expr[: -len("/**")] or "/"
        return base == "/" or entity == base or entity.startswith(base + "/")
    return entity == expr
