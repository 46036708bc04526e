"""The paper's Table 3 (FedSkill against federated baselines) and Table 4 (the base-model study), over 5 seeds.

    python benchmarks/paper_tables.py --out-root runs/paper-tables [--jobs N] ...
    python benchmarks/paper_tables.py --render-only

The command's entry point; the code is the package benchmarks/tables/ (its __init__.py says
which module does what). What each option does, how unfinished runs are resumed and what is
written where: benchmarks/tables/cli.py, or --help.
"""

from __future__ import annotations

import sys

from tables.cli import main

if __name__ == "__main__":
    sys.exit(main())
