"""The motion-file tests share their small test files (kg_mocap_files), imported from this folder."""

from __future__ import annotations

import sys
from pathlib import Path

if str(Path(__file__).parent) not in sys.path:
    sys.path.insert(0, str(Path(__file__).parent))
