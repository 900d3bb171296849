"""``garbi-log export --format parquet``: the CSV export's tables, typed, as Parquet files.

Same file per topic (``.parquet`` for ``.csv``), same rows in the same order, same columns
in the same order (``export.py`` makes the rows for both). What Parquet adds is types, so a
season of dives is one DuckDB or pandas query away::

    SELECT dive, count(*) FROM 'season/agent.episode.parquet' GROUP BY dive
    pandas.read_parquet("season/agent.reward.parquet")

A column's type is what its values are: booleans ``bool``; integers ``int64`` (``uint64``
if some do not fit, e.g. a protobuf ``uint64``); numbers, or integers mixed with numbers,
``float64``; anything mixed with text ``string``, each value written as the CSV writes it.
An empty CSV cell (a missing field, JSON null, NaN or infinity) is a null. A column that is
null throughout is ``int64`` for the leading integer columns and ``float64`` otherwise (a
null in these logs is a number that was not finite or not there).

Rows are spilled every ``SPILL_ROWS`` into an anonymous temporary file as Arrow IPC
streams, each batch with its own types; at close the batches' types are merged, every batch
is cast to them, and they are written in row groups of ``ROW_GROUP_ROWS``, atomically
(``cli_common.atomic_save``). So memory stays bounded (a batch per topic, one row group),
and a column whose type changes late (an integer field that turns out to hold numbers) is
typed right for the whole file.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.ipc as ipc
import pyarrow.parquet as pq

from garbi_hil.cli_common import atomic_save
from garbi_hil.review.export import TopicColumns

SPILL_ROWS = 5_000
"""Rows of a topic kept in memory (as Python values) before they go to its temporary file:
a folder export holds a batch for every topic at once."""
ROW_GROUP_ROWS = 65_536
"""Rows per Parquet row group: batches are joined up to this at close, one at a time."""
COMPRESSION = "zstd"
INTEGER_COLUMNS = frozenset({"log_time_ns", "publish_time_ns", "sequence"})
INT64_MIN, INT64_MAX, UINT64_MAX = -(2**63), 2**63 - 1, 2**64 - 1

_RANK = {pa.null(): 0, pa.bool_(): 1, pa.int64(): 2, pa.uint64(): 3, pa.float64(): 4,
         pa.string(): 5}


def column_type(values: list[Any]) -> pa.DataType:
    """The narrowest of bool, int64, uint64, float64, string that holds ``values``."""
    kinds = {type(v) for v in values if v is not None}
    if not kinds:
        return pa.null()
    if kinds == {bool}:
        return pa.bool_()
    if kinds <= {int, bool}:
        ints = [v for v in values if v is not None]
        low, high = min(ints), max(ints)
        if INT64_MIN <= low and high <= INT64_MAX:
            return pa.int64()
        return pa.uint64() if 0 <= low and high <= UINT64_MAX else pa.string()
    if kinds <= {int, bool, float}:
        return pa.float64()
    return pa.string()


def merge_types(a: pa.DataType, b: pa.DataType) -> pa.DataType:
    """The type that holds both: null gives way to anything, text takes anything, and
    numbers of different kinds meet in float64."""
    if a == b:
        return a
    low, high = sorted((a, b), key=_RANK.__getitem__)
    if low == pa.null() or high == pa.string():
        return high
    if low == pa.bool_() and high == pa.int64():
        return pa.int64()
    return pa.float64()


def utf8(text: str) -> str:
    """Text Parquet can hold: a lone surrogate (from a JSON escape in a foreign log) is
    written as the CSV export writes it, backslash-escaped."""
    try:
        text.encode("utf-8")
        return text
    except UnicodeEncodeError:
        return text.encode("utf-8", "backslashreplace").decode("utf-8")


def column_array(values: list[Any], kind: pa.DataType) -> pa.Array:
    if kind == pa.string():  # as the CSV writer writes a cell
        values = [v if v is None or isinstance(v, str) else str(v) for v in values]
        try:
            return pa.array(values, type=kind)
        except UnicodeEncodeError:
            return pa.array([None if v is None else utf8(v) for v in values], type=kind)
    elif kind == pa.float64():
        values = [None if v is None else float(v) for v in values]
    elif kind == pa.int64() or kind == pa.uint64():
        values = [None if v is None else int(v) for v in values]
    return pa.array(values, type=kind)


class TopicParquet:
    """One topic's Parquet file, with ``TopicCsv``'s calls: ``add`` a row (a dict of
    column -> value), ``close`` to write the file, ``discard`` to give up."""

    def __init__(self, path: Path):
        self.path = path
        self.layout = TopicColumns()
        self.columns = self.layout.names
        self.rows = 0
        self._pending: list[list[Any]] = []
        self._body = None  # tempfile.TemporaryFile once the rows are many
        self._spans: list[tuple[int, int]] = []  # (offset, length) of each spilled batch

    def add(self, row: dict[str, Any]) -> None:
        self._pending.append(self.layout.values(row, None))
        self.rows += 1
        if len(self._pending) >= SPILL_ROWS:
            self._spill()

    def _batch(self) -> pa.Table:
        rows = self._pending
        width = max(len(r) for r in rows)
        arrays, names = [], [utf8(c) for c in self.columns[:width]]
        for i in range(width):
            values = [r[i] if i < len(r) else None for r in rows]
            arrays.append(column_array(values, column_type(values)))
        return pa.Table.from_arrays(arrays, names=names)

    def _spill(self) -> None:
        table = self._batch()
        if self._body is None:  # no name: nothing is left behind if the process dies
            self._body = tempfile.TemporaryFile("w+b", dir=self.path.parent)
        start = self._body.seek(0, 2)
        with ipc.new_stream(self._body, table.schema) as stream:
            stream.write_table(table)
        self._spans.append((start, self._body.tell() - start))
        self._pending = []

    def _batches(self):
        """The spilled batches, then the rows still in memory, one table at a time."""
        for start, length in self._spans:
            self._body.seek(start)
            yield ipc.open_stream(pa.py_buffer(self._body.read(length))).read_all()
        if self._pending:
            yield self._batch()

    def _schema(self) -> pa.Schema:
        types: dict[str, pa.DataType] = {}
        for start, length in self._spans:
            self._body.seek(start)
            for f in ipc.open_stream(pa.py_buffer(self._body.read(length))).schema:
                types[f.name] = merge_types(types.get(f.name, pa.null()), f.type)
        names = [utf8(c) for c in self.columns]
        if self._pending:
            for i, name in enumerate(names):
                values = [r[i] for r in self._pending if i < len(r)]
                types[name] = merge_types(types.get(name, pa.null()), column_type(values))
        fields = []
        for name in names:
            kind = types.get(name, pa.null())
            if kind == pa.null():
                kind = pa.int64() if name in INTEGER_COLUMNS else pa.float64()
            fields.append(pa.field(name, kind))
        return pa.schema(fields)

    def close(self) -> None:
        try:
            schema = self._schema()
            with atomic_save(self.path, "wb", durable=False) as out:
                writer = pq.ParquetWriter(out, schema, compression=COMPRESSION)
                try:
                    group: list[pa.Table] = []
                    for batch in self._batches():
                        group.append(conform(batch, schema))
                        if sum(t.num_rows for t in group) >= ROW_GROUP_ROWS:
                            _write_group(writer, group)
                            group = []
                    if group:
                        _write_group(writer, group)
                finally:
                    writer.close()
        finally:
            self.discard()

    def discard(self) -> None:
        if self._body is not None:
            self._body.close()
            self._body = None
        self._pending = []
        self._spans = []


def _write_group(writer: pq.ParquetWriter, tables: list[pa.Table]) -> None:
    table = pa.concat_tables(tables)
    writer.write_table(table, row_group_size=table.num_rows)  # one row group


def conform(table: pa.Table, schema: pa.Schema) -> pa.Table:
    """``table`` with ``schema``'s columns: cast where the batch's own type was narrower,
    nulls where the batch had no such column yet. A batch's columns are the first of the
    topic's columns, in the same order (``TopicParquet._batch``), so they are matched by
    position: by name it would cost a search per column, quadratic in a wide topic."""
    arrays = []
    for i, field in enumerate(schema):
        if i < table.num_columns:
            column = table.column(i)
            arrays.append(column if column.type == field.type else column.cast(field.type))
        else:
            arrays.append(pa.nulls(table.num_rows, field.type))
    return pa.Table.from_arrays(arrays, schema=schema)
