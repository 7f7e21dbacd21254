"""The code version every result records: the package version and a digest of its source.

    from magijax.version import code_version
    code_version()   # '0.1.0+f81cda9372642631'

A leaf module (it imports nothing of magijax), so that the grid, the experiment scripts and occupancy training
can all fingerprint their results with it.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

_CODE_VERSION: list = []


def code_version() -> str:
    """The package's version and the SHA-256 of its source (every ``.py`` file under ``magijax/``, by
    relative path): any edit of the code that runs an episode gives another version, so a result made by
    other code is never taken for this code's."""
    if not _CODE_VERSION:
        from importlib import metadata

        root = Path(__file__).resolve().parent
        h = hashlib.sha256()
        for f in sorted(root.rglob("*.py")):
            h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
        try:
            version = metadata.version("magijax")
        except metadata.PackageNotFoundError:
            version = "unknown"
        _CODE_VERSION.append(f"{version}+{h.hexdigest()[:16]}")
    return _CODE_VERSION[0]
