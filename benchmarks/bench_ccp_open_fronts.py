"""How often outerwear is worn open in the CCP label maps (issue 10's evidence for the open-front
coat template): for each outerwear garment (CCP's coat group: blazer, cape, cardigan, coat, jacket,
suit) of at least 2,000 pixels, on its upper-torso rows (20-50 % of its height), is there top, dress
or skin at the middle of its span? A garment is counted open when most of those rows say yes.

    .venv/bin/python benchmarks/bench_ccp_open_fronts.py [--ccp ../shared/data/ccp]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ccp", default=str(ROOT.parent / "shared" / "data" / "ccp"))
    args = p.parse_args()
    root = Path(args.ccp)
    lab = json.loads((root / "labels.json").read_text())
    groups = lab["garverse_categories"]
    names = {int(k): v for k, v in lab.items() if k.isdigit()}
    skin = next(int(k) for k, v in names.items() if v == "skin")
    outer, beneath = set(groups["coat"]), np.array(sorted(set(groups["top"]) | set(groups["dress"]) | {skin}))
    counts: dict[str, list[int]] = {}
    for path in sorted((root / "labels").glob("*.png")):
        labels = np.array(Image.open(path))
        for cid in sorted(set(np.unique(labels).tolist()) & outer):
            mask = labels == cid
            if mask.sum() < 2000:
                continue
            rows = np.flatnonzero(mask.any(axis=1))
            top, height = rows[0], rows[-1] - rows[0]
            votes = []
            for r in range(top + height // 5, top + height // 2):
                cols = np.flatnonzero(mask[r])
                if len(cols) < 10:
                    continue
                mid = (cols[0] + cols[-1]) // 2
                votes.append(np.isin(labels[r, max(mid - 3, 0): mid + 4], beneath).any())
            if votes:
                c = counts.setdefault(names[cid], [0, 0])
                c[0] += int(np.mean(votes) > 0.5)
                c[1] += 1
    total_open, total = sum(a for a, _ in counts.values()), sum(b for _, b in counts.values())
    print(json.dumps({"open_of_outerwear": f"{total_open}/{total}",
                      "per_label": {k: f"{a}/{b}" for k, (a, b) in sorted(counts.items())}}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
