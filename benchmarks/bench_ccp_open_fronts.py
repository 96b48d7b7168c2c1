"""How often outerwear is worn open in the CCP label maps (issue 10's evidence for the open-front
coat template): for each outerwear garment (CCP's coat group: blazer, cape, cardigan, coat, jacket,
suit) of at least 2,000 pixels, on its upper-torso rows (20-50 % of its height), is there top, dress
or skin at the middle of its span? A garment is counted open when most of those rows say yes.

``--lengths``: where outerwear ends, the evidence for the coat's length distribution
(``core.categories``, the coat's ``length`` skew): on the train split's photos with outerwear (all
its labels together, >= 500 px) and shoes in view (the whole figure), the lowest outerwear row as a
fraction of the person's labelled height (top of the head 0, soles 1); percentiles and a histogram.

    .venv/bin/python benchmarks/bench_ccp_open_fronts.py [--ccp ../shared/data/ccp] [--lengths]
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
    p.add_argument("--lengths", action="store_true", help="where outerwear hems lie (train split)")
    args = p.parse_args()
    root = Path(args.ccp)
    if args.lengths:
        return hem_positions(root)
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


def hem_positions(root: Path) -> int:
    lab = json.loads((root / "labels.json").read_text())
    names = {int(k): v for k, v in lab.items() if k.isdigit()}
    outer = sorted(lab["garverse_categories"]["coat"])
    footwear = [k for k, v in names.items() if v in ("boots", "flats", "heels", "loafers", "pumps", "sandals",
                                                     "shoes", "sneakers", "wedges", "socks")]
    fractions = []
    for i in json.loads((root / "split.json").read_text())["train"]:
        labels = np.array(Image.open(root / "labels" / f"{i}.png"))
        mask = np.isin(labels, outer)
        if mask.sum() < 500 or not np.isin(labels, footwear).any():
            continue
        person = np.flatnonzero((labels > 0).any(axis=1))
        top, bottom = person[0], person[-1]
        fractions.append((np.flatnonzero(mask.any(axis=1))[-1] - top) / max(bottom - top, 1))
    f = np.array(fractions)
    edges = [0, 0.45, 0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8, 0.9, 1.0]
    print(json.dumps({"photos": len(f), "percentiles_10_25_50_75_90": np.percentile(f, [10, 25, 50, 75, 90]).round(3).tolist(),
                      "histogram": {f"{a:.2f}-{b:.2f}": int(n) for a, b, n in zip(edges, edges[1:], np.histogram(f, edges)[0])}},
                     indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
