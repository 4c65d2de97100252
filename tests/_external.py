"""Where the external test data are: ``SCPIPE_EXTERNAL_DATA`` if set, else
``../shared/data/external`` beside the repository. Tests that need them skip with a reason
when the folder is absent; the files are never copied into the repository."""

from __future__ import annotations

import os
from pathlib import Path

EXTERNAL = Path(
    os.environ.get("SCPIPE_EXTERNAL_DATA")
    or Path(__file__).resolve().parents[1].parent / "shared" / "data" / "external"
)
