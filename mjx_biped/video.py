"""``python -m mjx_biped.video``: see ``mjx_biped.cli.video``."""

import sys

from mjx_biped.cli.video import main

if __name__ == "__main__":
    sys.exit(main())
