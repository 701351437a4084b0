"""``python -m mjx_biped.online``: see ``mjx_biped.cli.online``."""

import sys

from mjx_biped.cli.online import main

if __name__ == "__main__":
    sys.exit(main())
