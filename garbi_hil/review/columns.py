"""A topic's table columns, the one layout both exports share: ``export.py`` writes it as
CSV and ``parquet.py`` as Parquet, each importing it from here (not from each other)."""

from __future__ import annotations

import json
from typing import Any

LEADING = ("log_time_ns", "t_s", "publish_time_ns", "sequence")
MAX_COLUMNS = 1_000
"""Most columns in one topic's table, ``EXTRA`` included. A real topic has a few dozen; a
foreign or hostile log can hold a new JSON key in every record, and a table as wide as the
log is long costs time and memory per row times columns (and the readers choke on it)."""
EXTRA = "extra_fields"
"""The column that a topic's last slot goes to: the row's fields that found no column
under ``MAX_COLUMNS``, as one JSON object (flattened name -> value), so nothing is lost.
The name is reserved: a field of that name always goes in there too (and makes the
column, even below the cap)."""


class TopicColumns:
    """A topic's columns, in order of first appearance, at most ``MAX_COLUMNS``: fields
    beyond go into ``EXTRA`` as JSON, counted in ``extra_values`` (values) and
    ``extra_rows`` (rows that had any; a field named ``EXTRA`` goes there uncounted).
    The work per row is the row's size plus the table's width, so an export costs rows
    times columns, never more."""

    PINNED = frozenset(LEADING) | {"dive", "vehicle"}  # always a column of its own

    def __init__(self) -> None:
        self.names: list[str] = list(LEADING)
        self._index = {c: i for i, c in enumerate(self.names)}
        self.extra_values = 0
        self.extra_rows = 0

    def _room(self) -> bool:
        return len(self.names) < MAX_COLUMNS - (EXTRA not in self._index)

    def _add(self, name: str) -> int:
        self._index[name] = len(self.names)
        self.names.append(name)
        return self._index[name]

    def values(self, row: dict[str, Any], empty: Any) -> list[Any]:
        """``row`` (column -> value) as a list in column order, ``empty`` where it has no
        value; new fields get columns while there is room."""
        extra: dict[str, Any] = {}
        placed: list[tuple[int, Any]] = []
        for key, value in row.items():
            i = self._index.get(key) if key != EXTRA else None
            if i is None and key != EXTRA and (self._room() or key in self.PINNED):
                i = self._add(key)
            if i is None:
                extra[key] = value
            else:
                placed.append((i, value))
        if extra:
            i = self._index.get(EXTRA)
            if i is None:
                i = self._add(EXTRA)
            placed.append((i, json.dumps(extra, ensure_ascii=False)))
            beyond = len(extra) - (EXTRA in extra)  # the reserved name is not the cap's
            if beyond:
                self.extra_values += beyond
                self.extra_rows += 1
        values = [empty] * len(self.names)
        for i, value in placed:
            values[i] = value
        return values
