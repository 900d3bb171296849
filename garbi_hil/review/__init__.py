"""Post-dive review of garbi-agent MCAP dive logs: the library behind ``garbi-log``.

* ``reader.read_dive_log(path)``: every message of a log, finished or cut short by a
  crash (``DiveLog``: ``messages``, ``metadata``, ``complete``, ``error``...). The one
  reader of dive logs; ``reader.read_log(path, topics)`` / ``reader.iter_messages`` read
  only some topics, fast. Any file at all is safe to read: damage is skipped and counted,
  ``LogError`` only if the file cannot be read at all.
* ``summary.summarize(path) -> dict`` and ``summary.format_summary(dict) -> str``.
* ``plots.write_plots(path, out_dir) -> list[Path]``; ``plots.PlotData.read(path)``.
  Both stream (``iter_messages``) and fold the per-step topics as they read, so their
  memory does not scale with a long learning dive the way ``read_log`` would.
* ``export.export_csv(path, out_dir, topics=None)``; ``export.export_tables(dives,
  out_dir, topics, "csv"|"parquet")``: one table per topic from one log or many (with
  ``dive`` and ``vehicle`` columns; ``export.find_logs(folder)``), as CSV or typed Parquet
  (``parquet.TopicParquet``); ``tlog.export_tlog(path, out_dir)``: the MAVLink messages
  as a ``.tlog``.
* ``extract.extract_policy(path, out, which="last"|"best", window=10)``.
* ``recover.recover_log(path, out)`` and ``recover.describe(result)``.
* ``cli.main(argv)``: the ``garbi-log`` command.

Every file they write goes through ``garbi_hil.io.atomic.atomic_save``.
"""
