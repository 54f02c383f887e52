#!/usr/bin/env python
"""Regenerate the gyn1 case: cases/gyn1.yaml and cases/gyn1/*.stl (binary STL, mm).

Deterministic: running it twice gives byte-identical files. Prints the geometry
numbers quoted in cases/README.md.

    python scripts/make_gyn1.py [--out-dir cases] [--quiet]
"""

from __future__ import annotations

import argparse
import pathlib
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # allow running without installing the package
    sys.path.insert(0, str(REPO))

from jointopt.testing import phantoms  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out-dir", type=pathlib.Path, default=REPO / "cases")
    parser.add_argument("--quiet", action="store_true", help="do not print the summary")
    args = parser.parse_args(argv)
    path = phantoms.write_gyn1_case(args.out_dir)
    if not args.quiet:
        summary = phantoms.case_summary(path)
        print(f"wrote {path}")
        for name, ext in summary["bbox_mm"].items():
            lo, hi = summary["bounds_mm"][name]
            print(
                f"  {name:12s} volume {summary['volume_cm3'][name]:8.3f} cm3  faces {summary['faces'][name]:6d}  "
                f"bbox {ext[0]:.2f} x {ext[1]:.2f} x {ext[2]:.2f} mm  "
                f"z {lo[2]:.2f}..{hi[2]:.2f}"
            )
        for (a, b), gap in summary["gap_mm"].items():
            print(f"  gap {a:>10s} - {b:<10s} {gap:7.3f} mm")
        print(f"  entry centre offset from implant surface: {summary['entry_offset_mm']:.2e} mm")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
