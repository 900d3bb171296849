"""garbi-log from a checkout: ``python tools/garbi_log.py summary dives/x.mcap``.

A thin wrapper; the command lives in ``garbi_hil.review.cli`` (installed as ``garbi-log``).
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from garbi_hil.review.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
