"""The synthesis stage: build the LOD databases, the fine dataset with renders, and the PCA models.

Layout of the output directory::

    OUT/manifest.json                      run manifest: config, counts, split, PCA report
    OUT/<database>/manifest.json           per-database manifest: one record per finished item
    OUT/<database>/<category>/<index>/     one item (written atomically, ``item.json`` last)
    OUT/pca/<category>.npz                 statistical garment model (paper Eq. 4)

Runs are deterministic for a seed (item seeds do not depend on worker count or order) and
resumable: a rerun with the same configuration skips items whose directory is complete; any other
change than counts, categories and workers (seed, simulation, camera, appearance or phenotype
distributions, ...) is refused. File names: :mod:`garverse.io.layout`.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import logging
import multiprocessing as mp
import os
from pathlib import Path
from typing import Callable

import numpy as np

from garverse.io.config_dict import ConfigDictError, dataclass_to_dict
from garverse.io.layout import MANIFEST, database_manifest, pca_file
from garverse.io.manifest import ManifestError, new_manifest, read_manifest, write_manifest
from garverse.synth.config import DATABASES, SYNTH_SCHEMA_VERSION, SynthConfig
from garverse.synth import items as synth_items

logger = logging.getLogger(__name__)

ProgressFn = Callable[[str, int, int], None]


def _worker_init() -> None:
    from garverse.core.compute import configure_threads

    configure_threads()


def _run_item(database: str, config: SynthConfig, category: str, index: int, root: str) -> dict:
    return synth_items.ITEM_FUNCTIONS[database](config, category, index, Path(root))


def _check_writable(root: Path) -> None:
    try:
        root.mkdir(parents=True, exist_ok=True)
        probe = root / ".write_probe"
        probe.write_text("ok")
        probe.unlink()
    except OSError as exc:
        raise OSError(f"output directory {root} is not writable: {exc.strerror or exc}") from exc


#: Config fields a resume may change (the others must match the manifest's).
RESUMABLE_FIELDS = ("num_fine", "workers", "categories")


def changed_fields(old: SynthConfig, new: SynthConfig) -> list[str]:
    """Fields other than :data:`RESUMABLE_FIELDS` in which two configs differ."""
    return [f.name for f in dataclasses.fields(SynthConfig)
            if f.name not in RESUMABLE_FIELDS and getattr(old, f.name) != getattr(new, f.name)]


def _new_synth_manifest(stage: str, config: SynthConfig, **extra) -> dict:
    return new_manifest(stage, dataclass_to_dict(config), synth_schema_version=SYNTH_SCHEMA_VERSION, **extra)


def _load_or_create_manifest(root: Path, config: SynthConfig) -> dict:
    path = root / MANIFEST
    if path.exists():
        manifest = read_manifest(path)
        if manifest.get("stage") != "synth":
            raise ManifestError(f"{path} is not a synth manifest")
        version = manifest.get("synth_schema_version", 1)
        if version != SYNTH_SCHEMA_VERSION:
            raise ManifestError(f"{path}: synthesised with synth schema {version}, this version writes "
                                f"{SYNTH_SCHEMA_VERSION} (docs/dataset.md); use a new output directory")
        try:
            old = SynthConfig.from_dict(manifest["config"])
        except (KeyError, ConfigDictError) as exc:
            raise ManifestError(f"{path}: its config does not reload ({exc}); use a new output directory") from exc
        changed = changed_fields(old, config)
        if changed:
            raise ManifestError(f"{root} was synthesised with another configuration (differs in {changed}); "
                                "use a new output directory")
        return manifest
    return _new_synth_manifest("synth", config, databases={})


def split_indices(num: int, test_fraction: float, seed: int, category_index: int) -> dict[str, list[int]]:
    """Deterministic train/test split of fine-sample indices (80/20 by default)."""
    rng = np.random.default_rng([seed, 99, category_index])
    perm = rng.permutation(num)
    n_test = max(1, int(round(test_fraction * num))) if num > 1 else 0
    return {"train": sorted(int(i) for i in perm[n_test:]), "test": sorted(int(i) for i in perm[:n_test])}


def run_synth(config: SynthConfig, out_dir: str | os.PathLike, progress: ProgressFn | None = None,
              pack=None) -> dict:
    """Run (or resume) a synthesis. Returns the final run manifest.

    ``pack``: a :class:`garverse.synth.pack.LodPack` of simulated databases made with the same
    database settings (checked first); its style / detail / deformation items are unpacked instead
    of simulated, the others simulated as usual.
    """
    from garverse.core.categories import category_spec

    root = Path(out_dir)
    if pack is not None:
        pack.check_compatible(config)
    _check_writable(root)
    manifest = _load_or_create_manifest(root, config)
    if pack is not None:
        manifest["pack"] = {"path": str(pack.path), "made_by": pack.manifest.get("made_by")}
    manifest["config"] = dataclass_to_dict(config)
    db_manifests = {}
    for db in DATABASES:
        p = root / database_manifest(db)
        db_manifests[db] = read_manifest(p) if p.exists() else _new_synth_manifest(f"synth.{db}", config, database=db)

    ctx = mp.get_context("spawn")
    pool = cf.ProcessPoolExecutor(max_workers=config.workers, mp_context=ctx, initializer=_worker_init) \
        if config.workers > 1 else None
    try:
        for db in DATABASES:
            tasks = [(c, i) for c in config.categories for i in range(config.count(db))]
            pending = [(c, i) for c, i in tasks if not synth_items.is_done(root, db, c, i)]
            items = db_manifests[db]["items"]
            for c, i in tasks:
                if (c, i) not in pending and f"{c}/{i:05d}" not in items:
                    items[f"{c}/{i:05d}"] = synth_items.read_record(root, db, c, i)
            logger.info("%s: %d items, %d pending", db, len(tasks), len(pending))
            done = len(tasks) - len(pending)
            if progress:
                progress(db, done, len(tasks))
            if pack is not None:
                packed = [(c, i) for c, i in pending if pack.has(db, c, i)]
                for c, i in packed:
                    items[f"{c}/{i:05d}"] = pack.unpack(db, c, i, root)
                    done += 1
                    if progress:
                        progress(db, done, len(tasks))
                unpacked = set(packed)
                pending = [t for t in pending if t not in unpacked]
                logger.info("%s: %d unpacked, %d to simulate", db, len(packed), len(pending))
            if pool is None:
                results = (((c, i), _run_item(db, config, c, i, str(root))) for c, i in pending)
            else:
                futures = {pool.submit(_run_item, db, config, c, i, str(root)): (c, i) for c, i in pending}
                results = ((futures[f], f.result()) for f in cf.as_completed(futures))
            for (c, i), record in results:
                items[f"{c}/{i:05d}"] = record
                done += 1
                write_manifest(root / database_manifest(db), db_manifests[db])
                if progress:
                    progress(db, done, len(tasks))
            write_manifest(root / database_manifest(db), db_manifests[db])
            manifest["databases"][db] = {"manifest": database_manifest(db),
                                         "counts": {c: config.count(db) for c in config.categories}}
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)

    manifest["split"] = {c: split_indices(config.count("fine"), config.test_fraction, config.seed, category_spec(c).class_id)
                         for c in config.categories}
    manifest["pca"] = fit_pca_models(root, config)
    write_manifest(root / MANIFEST, manifest)
    return manifest


def fit_pca_models(root: Path, config: SynthConfig) -> dict:
    """PCA (paper Eq. 4) over each category's usable style items (``synth.items.usable_styles``: not
    blown up); reports reconstruction errors and the items left out."""
    from garverse.garment.pca import NUM_COMPONENTS, fit_pca, reconstruction_error_mm

    report = {}
    for c in config.categories:
        usable = synth_items.usable_styles(config, root, c)
        garments = np.stack([synth_items.load_style(root, c, i) for i in usable])
        model = fit_pca(c, garments, NUM_COMPONENTS)
        (root / pca_file(c)).parent.mkdir(exist_ok=True)
        model.save(root / pca_file(c))
        err = reconstruction_error_mm(model, garments)
        report[c] = {"file": pca_file(c), "num_components": model.num_components,
                     "num_garments": int(len(garments)),
                     "blown_up_styles": sorted(set(range(config.count("style"))) - set(usable)),
                     "explained_variance": float(model.explained_variance_ratio.sum()),
                     "train_error_mean_mm": err["mean_mm"], "train_error_max_mm": err["max_mm"]}
    return report
