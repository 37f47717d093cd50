"""The `fsd` command as installed (pyproject.toml `[project.scripts]`): the shared CLI of
fsd_common.cli, given the services' registry explicitly."""

from __future__ import annotations

import sys

from fsd_common.cli import main as _main
from services.registry import REGISTRY


def main(argv: list[str] | None = None) -> int:
    return _main(argv, REGISTRY)


if __name__ == "__main__":
    sys.exit(main())
