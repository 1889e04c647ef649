"""``python -m spatiallm_rgbb.bench [--quick] ...`` (same as ``spatiallm-rgbb bench``)."""

import sys

from .command import main

if __name__ == "__main__":
    sys.exit(main())
