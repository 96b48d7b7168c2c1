"""Ship a trained coarse estimator (``garverse train coarse``'s output) with the statistical garment
models it decodes with: ``src/garverse/assets/coarse/coarse_estimator.safetensors`` +
``provenance.json``, and ``src/garverse/assets/pca/<category>.npz`` + ``provenance.json``.

The estimator's PCA models are written once, compactly (float32 mean, float16 components:
``GarmentPCA.save(compact=True)``), as the shipped statistical models; the shipped estimator keeps
only its network, its coefficient scales and each PCA file's SHA-256 (``external_pca``), so the
two cannot drift apart and the PCA is not stored twice. The script checks that the shipped
estimator, loaded back the way ``garverse reconstruct`` loads it, decodes the same garments as the
trained one (to the compact PCA's precision) and prints the difference.

    .venv/bin/python scripts/ship_coarse.py --run runs/coarse --synth runs/train
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT / "src" / "garverse" / "assets"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", required=True, help="a finished `garverse train coarse` output directory")
    p.add_argument("--synth", required=True, help="the synthesis it was trained on (for its PCA report)")
    args = p.parse_args()

    import torch

    from garverse.core.compute import configure_threads
    from garverse.io.atomic import write_json
    from garverse.io.checkpoint import load_checkpoint, save_checkpoint
    from garverse.models.coarse import (CoarseEstimatorConfig, file_sha256, load_coarse_estimator, strip_pca)
    from garverse.synth.config import SYNTH_SCHEMA_VERSION, transfer_flag

    configure_threads()
    run, synth = Path(args.run), Path(args.synth)
    ckpt = run / "coarse_estimator.safetensors"
    manifest = json.loads((run / "manifest.json").read_text())
    synth_manifest = json.loads((synth / "manifest.json").read_text())
    trained = load_coarse_estimator(ckpt)
    state_dict, config, metadata = load_checkpoint(ckpt, CoarseEstimatorConfig)
    command = "scripts/ship_coarse.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])

    pca_dir, out_dir = ASSETS / "pca", ASSETS / "coarse"
    out_dir.mkdir(exist_ok=True)
    prov_path = pca_dir / "provenance.json"
    prov = {"models": {}, "data": {"synth_schema_version": SYNTH_SCHEMA_VERSION}, "made_by": command}
    digests = {}
    for cat, model in trained.pca_models.items():
        model.save(pca_dir / f"{cat}.npz", compact=True)
        digests[cat] = file_sha256(pca_dir / f"{cat}.npz")
        report = synth_manifest["pca"][cat]
        prov["models"][cat] = {**{k: report[k] for k in ("num_components", "num_garments", "blown_up_styles",
                                                          "explained_variance", "train_error_mean_mm")},
                               "made_by": f"garverse synth (pca/{cat}.npz of {synth}), stored compactly by {command}",
                               "sha256": digests[cat]}
        prov["data"].setdefault("style_garments_per_category", {})[cat] = report["num_garments"]
    write_json(prov_path, prov)

    meta = {**metadata, "external_pca": digests, "shipped_by": command,
            "trained_data": metadata.get("data"), "data": str(synth)}
    shipped = save_checkpoint(out_dir / "coarse_estimator", strip_pca(state_dict), config, meta)
    from garverse.garment.pca import load_shipped_pca

    load_shipped_pca.cache_clear()
    loaded = load_coarse_estimator(shipped)
    torch.manual_seed(0)
    x = torch.rand(4, 5, config.input_size, config.input_size) * 2 - 1
    worst = 0.0
    with torch.no_grad():
        for cat in config.categories:
            from garverse.models.coarse import class_ids_of

            ids = class_ids_of([cat] * len(x))
            a = trained.model(x, ids)
            b = loaded.model(x, ids)
            d = (trained.model.decode(a, cat) - loaded.model.decode(b, cat)).norm(dim=-1).max().item()
            worst = max(worst, d)
            print(f"{cat}: shipped vs trained decode, max vertex difference {d * 1000:.4f} mm")
    if worst > 1e-4:
        print(f"the shipped estimator differs by {worst * 1000:.3f} mm from the trained one", file=sys.stderr)
        return 1
    write_json(out_dir / "provenance.json", {
        "file": shipped.name, "bytes": shipped.stat().st_size, "made_by": command,
        "trained_by": metadata.get("command"), "trained_on": str(synth),
        "synthesis": f"garverse synth --preset train --out runs/train{transfer_flag(synth_manifest['config'])} "
                     "(databases unpacked from data/lod)",
        "steps": metadata.get("steps"), "seed": metadata.get("seed"),
        "final": {k: metadata.get(k) for k in ("final_train_loss", "final_val_loss", "metrics")},
        "seconds_per_step": manifest.get("result", {}).get("seconds_per_step"), "pca_sha256": digests,
    })
    print(f"wrote {shipped} ({shipped.stat().st_size / 1e6:.1f} MB) and {len(digests)} PCA models "
          f"({sum((pca_dir / f'{c}.npz').stat().st_size for c in digests) / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
