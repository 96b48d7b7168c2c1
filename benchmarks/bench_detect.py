"""Person detection when the face is hidden or the head is cut off by the frame (issue 11).

    .venv/bin/python benchmarks/bench_detect.py [--limit 90] [--split val] [--kinds orig cut hidden]
                                                [--out runs/bench_detect.json]

CCP's street photos show whole people; the photos users send also crop them at the shoulders or
hide the face behind a phone. Each CCP photo is read as it is (``orig``), then two copies are made
from that reading's landmarks:

* ``cut``: the rows above a line a quarter of the way from the shoulders to the mouth removed (the
  head is gone, the shoulders stay);
* ``hidden``: a grey (60) box over the head, 1.2 x the spread of the head landmarks on each side
  of their mean (2.2 x downwards).

On each copy ``vision.detect.find_people`` runs as ``garverse body`` runs it, and its first
(largest) person is compared with the intact photo's reading on the body landmarks (shoulders to
feet, BlazePose 11-32) that were seen there and lie inside the copy:

* found: photos where somebody was found;
* error: median landmark distance over the landmark box height of the intact reading, the smaller
  of the reading as labelled and with left and right exchanged; ">5 %" counts the readings off by
  more than 5 % (a wrong body, or someone else);
* swapped: readings closer with left and right exchanged (the person read as facing away);
* people: how many photos had 1, 2, 3... people found (CCP photos show one person each, some with
  passers-by behind);
* time: median seconds of ``find_people`` per photo (one thread).

Run it on an older commit (a git worktree) to compare: it imports nothing newer than
``find_people``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from _machine import describe_machine


def degrade(rgb: np.ndarray, uv: np.ndarray, kind: str) -> tuple[np.ndarray, int]:
    """The copy of ``rgb`` of ``kind`` and its row shift (rows removed above)."""
    if kind == "orig":
        return rgb, 0
    if kind == "cut":
        shoulder_v = min(uv[11, 1], uv[12, 1])
        mouth_v = max(uv[9, 1], uv[10, 1])
        cut = int(max(0, shoulder_v - 0.25 * (shoulder_v - mouth_v)))
        return np.ascontiguousarray(rgb[cut:]), cut
    if kind == "hidden":
        head = uv[:11]
        c, r = head.mean(0), 1.2 * max(float(np.ptp(head[:, 0])), 10.0)
        out = rgb.copy()
        out[int(max(0, c[1] - r)):int(max(0, c[1] + 1.2 * r)), int(max(0, c[0] - r)):int(max(0, c[0] + r))] = 60
        return out, 0
    raise ValueError(f"unknown kind {kind!r}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ccp", default=os.environ.get("GARVERSE_CCP", str(Path(__file__).resolve().parents[1].parent / "shared" / "data" / "ccp")))
    ap.add_argument("--split", default="val")
    ap.add_argument("--limit", type=int, default=90)
    ap.add_argument("--kinds", nargs="+", default=["orig", "cut", "hidden"])
    ap.add_argument("--out", default=None, help="write the per-photo records as JSON")
    args = ap.parse_args(argv)

    import torch
    from PIL import Image

    from garverse.vision.detect import NoPersonError, find_people

    torch.set_num_threads(1)
    root = Path(args.ccp)
    if not (root / "split.json").is_file():
        print(f"error: no CCP data at {root} (--ccp)", file=sys.stderr)
        return 2
    ids = json.loads((root / "split.json").read_text())[args.split][: args.limit]
    mirror = None
    print(describe_machine())
    records = {k: [] for k in args.kinds}
    for n, i in enumerate(ids):
        rgb = np.asarray(Image.open(root / "images" / f"{i}.jpg").convert("RGB"))
        ref = find_people(rgb)[0][0]
        if mirror is None:
            from garverse.vision.person import MIRROR

            mirror = list(MIRROR)
        uv, vis = ref.landmarks_uv, ref.visibility
        height = ref.landmark_box[3] - ref.landmark_box[1]
        for kind in args.kinds:
            img, shift = degrade(rgb, uv, kind)
            t = time.perf_counter()
            try:
                people = find_people(img)[0]
            except NoPersonError:
                people = []
            dt = time.perf_counter() - t
            rec = {"id": i, "people": len(people), "time_s": dt}
            if people:
                target = uv - [0, shift]
                sel = (vis >= 0.5) & (np.arange(33) >= 11) & (target[:, 1] >= 0)
                got = people[0].landmarks_uv
                e0 = float(np.median(np.linalg.norm(got[sel] - target[sel], axis=1)) / height)
                e1 = float(np.median(np.linalg.norm(got[mirror][sel] - target[sel], axis=1)) / height)
                rec.update(error=min(e0, e1), swapped=e1 < e0, tracked=bool(getattr(people[0], "tracked", False)))
            records[kind].append(rec)
        if (n + 1) % 10 == 0:
            print(f"  {n + 1}/{len(ids)} photos", flush=True)

    print(f"\nCCP {args.split}, {len(ids)} photos; error = median body-landmark distance / intact landmark box height")
    print(f"{'copy':8} {'found':>7} {'median err %':>13} {'>5 %':>5} {'swapped':>8} {'tracked':>8} {'time s':>7}  people found (photos with 0, 1, 2, ...)")
    for kind, recs in records.items():
        found = [r for r in recs if r["people"]]
        errs = [r["error"] for r in found]
        counts = np.bincount([r["people"] for r in recs]).tolist()
        print(f"{kind:8} {len(found):>3}/{len(recs):<3} {100 * statistics.median(errs) if errs else float('nan'):>13.2f} "
              f"{sum(e > 0.05 for e in errs):>5} {sum(r['swapped'] for r in found):>8} "
              f"{sum(r.get('tracked', False) for r in found):>8} {statistics.median(r['time_s'] for r in recs):>7.2f}  {counts}")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(records, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
