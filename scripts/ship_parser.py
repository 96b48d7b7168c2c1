"""Ship a finished ``garverse train parser`` run as the package's parser: copy its checkpoint to
``src/garverse/assets/parser/`` and write ``provenance.json`` beside it (the command, the data, the
counts, the validation metrics and the training time, from the run's manifest and checkpoint).

    .venv/bin/python scripts/ship_parser.py runs/parser_ship
    .venv/bin/python scripts/ship_parser.py runs/parser_ft_cut --cut-head   # the parser for cut-off heads
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    args = sys.argv[1:]
    cut_head = "--cut-head" in args
    args = [a for a in args if a != "--cut-head"]
    if len(args) != 1:
        raise SystemExit(__doc__)
    run = Path(args[0])
    manifest_path = run / "manifest.json"
    if not manifest_path.is_file():
        raise SystemExit(f"{run}: no manifest.json (the run is unfinished)")
    from garverse.io.checkpoint import load_checkpoint
    from garverse.vision.parser import ParserConfig

    ckpt = run / "garment_parser.safetensors"
    _, config, meta = load_checkpoint(ckpt, ParserConfig)  # checks the checksum and the config
    manifest = json.loads(manifest_path.read_text())
    dest = ROOT / "src" / "garverse" / "assets" / ("parser_cut_head" if cut_head else "parser")
    dest.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(ckpt, dest / ckpt.name)
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    steps = meta["steps"]
    prov = {
        "made_by": meta["command"],
        "init": meta.get("init"),
        "code_commit": commit,
        "data": {"ccp": "../shared/data/ccp (Clothing Co-Parsing copy, README there)",
                 "train_photos": meta["train_photos"], "val_photos": meta["val_photos"],
                 "synthetic": meta.get("synthetic")},
        "seed": meta["seed"], "steps": steps, "parameters": meta["parameters"],
        "val_metrics_network_resolution": meta["metrics"],
        "seconds_per_step": manifest["result"]["seconds_per_step"],
        "training_hours": round(steps * manifest["result"]["seconds_per_step"] / 3600, 2),
        "file_bytes": (dest / ckpt.name).stat().st_size,
    }
    (dest / "provenance.json").write_text(json.dumps(prov, indent=1) + "\n")
    print(json.dumps(prov, indent=1))


if __name__ == "__main__":
    main()
