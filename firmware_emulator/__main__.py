import sys

from firmware_emulator.cli import main

sys.exit(main())
