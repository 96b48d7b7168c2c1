"""Pack a synthesis's simulated databases (style, detail, deformation) into ``data/lod`` (or OUT),
so that ``garverse synth --preset train`` regenerates the fine samples from them without simulating
(``garverse.synth.pack``; format in ``garverse.io.lod_pack``).

    .venv/bin/python scripts/pack_lod.py runs/train [--out data/lod] [--category dress ...]
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", help="a synthesis directory (its databases may be unfinished)")
    p.add_argument("--out", default=str(ROOT / "data" / "lod"))
    p.add_argument("--category", action="append", default=None)
    args = p.parse_args()
    from garverse.synth.pack import pack_databases

    command = "scripts/pack_lod.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    m = pack_databases(args.run, args.out, tuple(args.category) if args.category else None, command)
    print(json.dumps({c: {"counts": e["counts"], "MB": round(e["bytes"] / 1e6, 2)} for c, e in m["categories"].items()},
                     indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
