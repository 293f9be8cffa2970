"""The `sogm` command line; the commands themselves are in sogm/commands/."""

from __future__ import annotations

import sys

from sogm.commands import run_command
from sogm.core.logs import console_logging


def main(argv: list[str] | None = None) -> int:
    console_logging()
    return run_command(list(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    sys.exit(main())
