"""The independent MCAP reader: ``tests/js/read_mcap.mjs`` on the TypeScript ``@mcap/core``
library (Foxglove's), run with Node, so that a log navd wrote is read back by code that is not
navd's writer nor the Python ``mcap`` package it uses."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

JS = Path(__file__).resolve().parent.parent / "js"


def node_read(path: Path) -> dict:
    """Summary of the MCAP file ``path`` as ``read_mcap.mjs`` prints it (JSON). Runs ``npm ci``
    in ``tests/js`` first when its modules are missing."""
    node = shutil.which("node")
    assert node, "node is needed for the independent MCAP reader"
    if not (JS / "node_modules" / "@mcap" / "core").is_dir():
        subprocess.run(["npm", "ci", "--no-audit", "--no-fund"], cwd=JS, check=True, capture_output=True,
                       timeout=300)
    out = subprocess.run([node, str(JS / "read_mcap.mjs"), str(path)], capture_output=True, text=True,
                         timeout=60, check=True)
    return json.loads(out.stdout)
