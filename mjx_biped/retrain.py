"""``python -m mjx_biped.retrain``: see ``mjx_biped.cli.retrain``."""

import sys

from mjx_biped.cli.retrain import main

if __name__ == "__main__":
    sys.exit(main())
