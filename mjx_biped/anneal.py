"""``python -m mjx_biped.anneal``: see ``mjx_biped.cli.anneal``."""

import sys

from mjx_biped.cli.anneal import main

if __name__ == "__main__":
    sys.exit(main())
