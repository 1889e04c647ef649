"""The synthetic ablation benchmark (paper Tables 4 and 5 at CPU scale).

    python examples/ablation_bench.py --quick          # smoke run, a few minutes
    python examples/ablation_bench.py --out docs/bench/real   # the real run

Same as ``spatiallm-rgbb bench``; see ``spatiallm_rgbb/bench/`` and ``docs/bench/README.md``.
"""

import sys

from spatiallm_rgbb.bench.command import main

if __name__ == "__main__":
    sys.exit(main())
