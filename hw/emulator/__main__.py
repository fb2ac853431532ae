"""``python -m hw.emulator``: the same as ``flexlab emulator``."""

import sys

from .cli import main

sys.exit(main())
