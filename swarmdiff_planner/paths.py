"""Where the project's data folders live (params/, bags/), found from the source checkout.

`SWARMDIFF_PARAMS` overrides the params folder, e.g. for an installed (non-editable) copy.
"""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
PARAMS_DIR = Path(os.environ.get("SWARMDIFF_PARAMS", REPO_ROOT / "params"))
ROBOTS_DIR = PARAMS_DIR / "robots"
SCENARIOS_DIR = PARAMS_DIR / "scenarios"
