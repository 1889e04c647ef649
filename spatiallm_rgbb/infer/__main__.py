"""``python -m spatiallm_rgbb.infer ...``: the ``infer`` command on its own."""

import sys

from .command import main

sys.exit(main())
