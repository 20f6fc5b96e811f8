"""Thin CLI: the speed benchmarks, written to benchmark.json (see diagrams/benchmark.py)."""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from diagrams.benchmark import main  # noqa: E402

if __name__ == "__main__":
    main()
