"""reference_scenario.py is a test helper beside its data, not a package module."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
