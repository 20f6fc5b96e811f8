"""Thin CLI: Bayesian imitation of the expert and its checks (see diagrams/imitation.py)."""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from diagrams.imitation import main  # noqa: E402

if __name__ == "__main__":
    main()
