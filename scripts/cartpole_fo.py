"""Thin CLI: the main job, the fully observable cart-pole reproduction (diagrams/cartpole_fo.py)."""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from diagrams.cartpole_fo import main  # noqa: E402

if __name__ == "__main__":
    main()
