"""Issue 34, item 6: the linearised bound of what one more pass tells against the map
(tsma_ros/studies/change_bound.py, whose docstring says what is computed); prints its section of
docs/evaluation.md.

Run: .venv/bin/python benchmarks/bound_change.py
"""

from __future__ import annotations

import time

from tsma_ros.studies import change_bound

if __name__ == "__main__":
    t = time.perf_counter()
    rows = change_bound.compute()
    print(change_bound.markdown(rows))
    print(f"({time.perf_counter() - t:.1f} s)")
