"""``python -m portopt_app [serve flags]``: exactly ``portopt serve`` (same flags, errors and
exit codes)."""

from __future__ import annotations

import sys

from portopt_core.cli import main as cli_main


def main(argv: list[str] | None = None) -> int:
    return cli_main(["serve", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
