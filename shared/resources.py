"""Where the shipped data lives: the ``deploy`` package's files, found with importlib.resources.

``deploy/`` (scenarios, service configs, Zenoh configs) is a package of data
that the wheel carries beside ``shared`` and ``services``, so the same lookup
finds the repository's ``deploy/`` from a checkout or an editable install,
and ``site-packages/deploy/`` from an installed wheel. Nothing here uses
``__file__``, the working directory or the environment.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path
from typing import Final

__all__ = ["DEPLOY_PACKAGE", "deploy_dir"]

DEPLOY_PACKAGE: Final = "deploy"


def deploy_dir(*parts: str) -> Path:
    """A path inside the shipped data: ``deploy_dir("scenarios")`` is ``.../deploy/scenarios``.

    A real file-system path, as the callers glob directories and open files by
    path (tomllib, JSON5 by file name); whether it exists is theirs to check.

    Raises:
        RuntimeError: the data is not installed as files (an import from a zip
            archive, which pip never produces).
    """
    root = files(DEPLOY_PACKAGE)
    if not isinstance(root, Path):
        raise RuntimeError(
            f"pvonav's {DEPLOY_PACKAGE!r} data is not on the file system ({root!r}); "
            "install the package with pip, not as a zip archive"
        )
    return root.joinpath(*parts)
