"""``python -m granjax.plot --readme-figures DIR [--fits FITS]``: regenerate the README figures."""

from __future__ import annotations

import argparse
import sys


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m granjax.plot", description=__doc__)
    ap.add_argument("--readme-figures", metavar="DIR", required=True,
                    help="write couette.png and incline.png into DIR")
    ap.add_argument("--fits", metavar="FITS", default=None,
                    help="folder with the example data (default: fits/ of the project)")
    args = ap.parse_args(argv)
    from ._readme import write_readme_figures

    for p in write_readme_figures(args.readme_figures, args.fits):
        print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
