"""Fault-injection suite (issue #7): the node graph under killed nodes, lossy / late / duplicated /
reordered messages, garbage on every input, corrupt bags and checkpoints, and unsafe targets.

Fast scenarios run in CI (``pytest tests/faults``); the slower multi-process ones are marked
``slow``; ``python -m tests.faults.report --out docs/faults.md`` measures every scenario over
several episodes and writes the table.
"""

import sys
from pathlib import Path

# The node-test helpers (tests/test_nodes_support.py) are a top-level module of tests/; make them
# importable when this package runs as ``python -m tests.faults.report`` too.
_TESTS = str(Path(__file__).resolve().parents[1])
if _TESTS not in sys.path:
    sys.path.insert(0, _TESTS)
