"""Reading a saved rerun recording (.rrd) back with rerun's own reader, for the viewer's tests."""
from __future__ import annotations

from collections import defaultdict

import numpy as np


def _values(column) -> list:
    import pyarrow as pa

    # nanosecond times do not fit Python's datetime: keep them as integers
    if pa.types.is_timestamp(column.type) or pa.types.is_duration(column.type):
        column = column.cast(pa.int64())
    return column.to_pylist()


class Recording:
    """The rows of an .rrd: ``static[entity][component]`` (the last static value) and
    ``at[entity][frame][component]`` (the last value logged at that frame), the
    entity paths as rerun writes them (``/world/hand/keypoints``); timestamps and
    durations as integer nanoseconds."""

    def __init__(self, path) -> None:
        from rerun.chunk import RrdReader

        self.static: dict[str, dict] = defaultdict(dict)
        self.at: dict[str, dict[int, dict]] = defaultdict(lambda: defaultdict(dict))
        self.rows: dict[str, list[dict]] = defaultdict(list)  # every timed row, as read
        for chunk in RrdReader(str(path)).stream().to_chunks():
            batch = chunk.to_record_batch()
            names = [n for n in batch.schema.names if not n.startswith("rerun.controls")]
            columns = {n: _values(batch.column(n)) for n in names}
            for r in range(batch.num_rows):
                row = {n: columns[n][r] for n in names if columns[n][r] is not None}
                if chunk.is_static:
                    self.static[chunk.entity_path].update(row)
                else:
                    self.rows[chunk.entity_path].append(row)
                    if "frame" in row:
                        self.at[chunk.entity_path][int(row["frame"])].update(row)

    def frames(self, entity: str) -> list[int]:
        return sorted(self.at[entity])

    def component(self, entity: str, component: str, frame: int) -> np.ndarray:
        """One frame's value of a component: its batch as an array."""
        return np.asarray(self.at[entity][frame][component])


def column_major(values) -> np.ndarray:
    """rerun's 3x3 matrices are stored column by column."""
    return np.asarray(values, dtype=np.float64).reshape(3, 3).T
