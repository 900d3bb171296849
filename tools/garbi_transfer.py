"""garbi-transfer from a checkout: ``python tools/garbi_transfer.py [POLICY] --targets 200``.

A thin wrapper; the command lives in ``garbi_hil.transfer.cli`` (installed as
``garbi-transfer``).
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from garbi_hil.transfer.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
