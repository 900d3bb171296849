"""``python tools/garbi_transfer.py``: the same as the ``garbi-transfer`` command."""

import sys

from garbi_hil.transfer.cli import main

if __name__ == "__main__":
    sys.exit(main())
