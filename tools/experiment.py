"""``cilm-experiment``: reproduce the paper's Table I and Figures 2-4 at a chosen scale.

Example::

    cilm-experiment table1 --scale quick --out outputs/table1_quick

Scales: ``smoke`` (about a minute, for tests), ``quick`` (see the README for sizes and timing),
``paper`` (5000 demonstrations, 5000 steps, batch 100, c_K = 1, c_N = 150, 200 test episodes).
Finished rows are skipped, so rerunning the same command resumes an interrupted experiment.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tools.cli import run


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cilm-experiment", description=__doc__.split("\n\n")[0])
    parser.add_argument("experiment", choices=("table1",), help="what to reproduce")
    parser.add_argument("--scale", choices=("smoke", "quick", "paper"), default="quick")
    parser.add_argument("--out", type=Path, default=None, help="default outputs/table1_<scale>")
    parser.add_argument("--seed", type=int, default=42)
    parser.add_argument("--workers", type=int, default=2, help="runs at once (one per core)")
    parser.add_argument(
        "--checkpoint",
        choices=("last", "best"),
        default="best",
        help="checkpoint shown in the tables (both are evaluated): best on validation (default) or last",
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> None:
        from cilm_policy.experiment import run_table1

        out = args.out or Path("outputs") / f"table1_{args.scale}"
        table = run_table1(out, args.scale, seed=args.seed, workers=args.workers, checkpoint=args.checkpoint)
        print(table.read_text())
        print(f"cilm-experiment: table {table}, LaTeX {out / 'table1.tex'}, figures in {out / 'figures'}")

    return run("cilm-experiment", body)


if __name__ == "__main__":
    sys.exit(main())
