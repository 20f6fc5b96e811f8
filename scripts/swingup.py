"""Thin CLI: the MPC-DDP expert swings the cart-pole up (see diagrams/swingup.py)."""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from diagrams.swingup import main  # noqa: E402

if __name__ == "__main__":
    main()
