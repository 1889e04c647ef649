"""``python -m spatiallm_rgbb <command> ...``: the same as the ``spatiallm-rgbb`` console script."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
