"""``lfbl-learn``: fit LFBL corrections from recorded logs."""

from __future__ import annotations

import argparse


def _parser() -> argparse.ArgumentParser:
    return argparse.ArgumentParser(
        prog="lfbl-learn",
        description=(
            "Fit LFBL corrections from recorded logs. No learner is implemented yet: the least-squares "
            "baseline, offline and online SAC and the preprocessing net are planned; today this "
            "command only prints this help."
        ),
    )


def main() -> int:
    parser = _parser()
    parser.parse_args()
    parser.print_help()
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
