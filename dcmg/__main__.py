"""``python -m dcmg`` is the same as the ``dcmg`` command."""

import sys

from dcmg.cli import main

sys.exit(main())
