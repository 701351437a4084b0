"""``python -m mjx_biped.launch``: see ``mjx_biped.cli.launch``."""

import sys

from mjx_biped.cli.launch import main

if __name__ == "__main__":
    sys.exit(main())
