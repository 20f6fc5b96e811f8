"""Thin CLI: the vision cart-pole reproduction (diagrams/cartpole_vision.py)."""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from diagrams.cartpole_vision import main  # noqa: E402

if __name__ == "__main__":
    main()
