"""``python -m mjx_biped.sweep``: see ``mjx_biped.cli.sweep``."""

import sys

from mjx_biped.cli.sweep import main

sys.exit(main())
