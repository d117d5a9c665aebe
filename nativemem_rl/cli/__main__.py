"""``python -m nativemem_rl.cli``."""

import sys

from nativemem_rl.cli import main

sys.exit(main())
