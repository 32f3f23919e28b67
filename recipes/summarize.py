"""Print the summary of a demonstration dataset (frames, towns, collisions, action histograms).

    python recipes/summarize.py data/roundabout_20k [--json] [--contact-sheet sheet.png [-n 16]]
"""

from __future__ import annotations

import argparse
import json
import sys

from semi_torchrl import data as ds
from semi_torchrl.data.undersampling import BRAKE_THRESHOLD, STEER_THRESHOLD


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("path", help="dataset directory (written by recipes/collect.py)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--brake-threshold", type=float, default=BRAKE_THRESHOLD)
    p.add_argument("--steer-threshold", type=float, default=STEER_THRESHOLD)
    p.add_argument("--contact-sheet", metavar="PNG", help="also write a grid of random frames")
    p.add_argument("-n", type=int, default=16, help="frames in the contact sheet")
    args = p.parse_args(argv)
    try:
        s = ds.summarize(args.path, brake_threshold=args.brake_threshold, steer_threshold=args.steer_threshold)
        if args.contact_sheet:
            ds.contact_sheet(args.path, args.contact_sheet, n=args.n)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    print(json.dumps(s, indent=1) if args.json else ds.format_summary(s))
    return s


if __name__ == "__main__":
    main()
