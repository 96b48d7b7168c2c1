"""Ship a finished fine-level training run (``garverse train normals|implicit|boundary``) as the
package's network of that kind: check that the checkpoint loads the way ``garverse reconstruct``
loads it, copy it to ``src/garverse/assets/<dir>/`` (``recon.fine.SHIPPED_FINE_MODELS``) and write
``provenance.json`` beside it (the command, the data and its counts, seed, steps, the validation
metrics and the training time, from the run's checkpoint metadata and manifest).

    .venv/bin/python scripts/ship_fine.py normal runs/normals
    .venv/bin/python scripts/ship_fine.py implicit runs/implicit
    .venv/bin/python scripts/ship_fine.py boundary runs/boundary
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT / "src" / "garverse" / "assets"


def _transfer_flag(data) -> str:
    from garverse.synth.config import transfer_flag

    try:
        return transfer_flag(json.loads((Path(data) / "manifest.json").read_text())["config"])
    except (OSError, KeyError, TypeError, ValueError):  # no synthesis there any more: say nothing
        return ""


def main() -> int:
    from garverse.recon.fine import SHIPPED_FINE_MODELS

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("kind", choices=sorted(SHIPPED_FINE_MODELS))
    p.add_argument("run", help="a finished training output directory")
    args = p.parse_args()
    run = Path(args.run)
    dest = ASSETS / SHIPPED_FINE_MODELS[args.kind]
    ckpt = run / dest.name
    manifest_path = run / "manifest.json"
    if not ckpt.is_file() or not manifest_path.is_file():
        print(f"error: {run}: no {dest.name} and manifest.json (not a finished `garverse train` run of the "
              f"{args.kind} model)", file=sys.stderr)
        return 2
    from garverse.models.boundary import load_boundary_predictor
    from garverse.models.implicit import load_implicit_surface
    from garverse.models.normals import load_normal_estimator

    loader = {"normal": load_normal_estimator, "implicit": load_implicit_surface,
              "boundary": load_boundary_predictor}[args.kind]
    try:
        loaded = loader(ckpt)  # checks the checksum, the config and the weights' shapes
    except ValueError as exc:
        print(f"error: {ckpt}: {exc}", file=sys.stderr)
        return 2
    meta = loaded.metadata
    manifest = json.loads(manifest_path.read_text())
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_suffix(".tmp")
    shutil.copyfile(ckpt, tmp)
    tmp.replace(dest)
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    result = manifest.get("result", {})
    steps = meta.get("steps")
    sps = result.get("seconds_per_step")
    prov = {
        "made_by": meta.get("command"),
        "code_commit": commit,
        "data": {"synthesis": Path(meta.get("data", "")).name,
                 "made_by": f"garverse synth --preset train --out runs/{Path(meta.get('data', '')).name}"
                            f"{_transfer_flag(meta.get('data'))} (the databases unpacked from data/lod)"},
        "data_counts": {k: meta[k] for k in ("train_samples", "val_samples", "categories") if k in meta},
        "seed": meta.get("seed"), "steps": steps,
        "parameters": sum(t.numel() for t in loaded.model.parameters()),
        "val_metrics": meta.get("metrics"),
        "final_losses": {k: meta[k] for k in ("final_train_loss", "final_val_loss") if k in meta},
        "seconds_per_step": sps,
        "training_hours": round(steps * sps / 3600, 2) if steps and sps else None,
        "file_bytes": dest.stat().st_size,
    }
    (dest.parent / "provenance.json").write_text(json.dumps(prov, indent=1) + "\n")
    print(json.dumps(prov, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
