"""Read a ``.rrd`` recording back: which entities it holds, with which components.

Uses Rerun 0.41's chunk reader (``rerun.chunk.RrdReader``), which needs no viewer or server.
"""

from __future__ import annotations

from pathlib import Path


def entities(path: str | Path) -> dict[str, dict[str, int]]:
    """``{entity_path: {component column: rows}}`` for every data chunk of the first recording.

    Component columns are named like ``Image:buffer`` or ``Points3D:positions``; the
    rows are summed over chunks (one row per log call).
    """
    from rerun.chunk import RrdReader

    out: dict[str, dict[str, int]] = {}
    for chunk in RrdReader(str(path)).stream():
        entity = str(chunk.entity_path).lstrip("/")  # "/world/camera" -> "world/camera"
        batch = chunk.to_record_batch()
        cols = out.setdefault(entity, {})
        for name in batch.schema.names:
            if ":" in name and not name.startswith("rerun.controls"):
                cols[name] = cols.get(name, 0) + int(chunk.num_rows)
    return out
