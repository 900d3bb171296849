"""Post-dive review of garbi-agent MCAP dive logs: the library behind ``garbi-log``.

* ``reader.read_log(path, topics)`` / ``reader.iter_messages``: fast, selective reading
  of finished and crash-truncated logs (``LogError`` if the file cannot be read at all).
* ``summary.summarize(path) -> dict`` and ``summary.format_summary(dict) -> str``.
* ``plots.write_plots(path, out_dir) -> list[Path]``.
* ``export.export_csv(path, out_dir, topics=None)``.
* ``extract.extract_policy(path, out, which="last"|"best", window=10)``.
* ``recover.recover_log(path, out)`` and ``recover.describe(result)``.
* ``cli.main(argv)``: the ``garbi-log`` command.
"""
