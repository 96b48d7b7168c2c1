"""Fine level on the synthetic test split (issue 9's benchmark; the paper's Tables 1-3), the true
category and body.

The coarse level here is the item's **ground-truth** posed coarse garment M_P: its T-posed coarse
garment M_C carried to the true body and posed by the transferred skinning
(``train.fine_data.posed_coarse_garment``, what the fine networks are trained conditioned on; as
``bench_coarse.py``'s true-body path, no estimated body or coefficients). Every fine variant starts
from that same M_P and the view's rendered image and masks, so fine and coarse are compared on
equal footing and the figures measure the fine level alone. Rows (variants), each against the posed
ground truth M_D:

- ``coarse``: M_P itself.
- ``fine``: the whole fine level, ``recon.fine.refine_garment`` (predicted normals, the implicit
  surface M_I in the narrow band around M_P, predicted boundary curves, registration of M_P onto
  M_I with ``register.curve_targets.register_to_curves``; the true body filled into M_I where M_P
  encloses it, ``recon.fine_surface.worn_on_body``, unless ``--no-body-fill``), pushed out of the true body as
  ``recon.fine.refine_person`` does: template topology.
- ``fine_no_silhouette``: the same run's garment before its last step, the silhouette fit
  (``FineConfig.silhouette``, session 17), pushed out of the body likewise; printed when the step
  is on (``--no-silhouette`` turns it off for every row).
- ``implicit_unregistered``: the same run's M_I as marching cubes gives it, unregistered (closed,
  hole-capped, topology lost: what the official code outputs; no boundary loops, so no boundary IoU).
- ``implicit_dense`` (``--dense``): the same network and view evaluated on **every** voxel of a grid
  (``recon.fine_surface.extract_surface`` with ``band_m = inf``; voxel ``--dense-voxel-mm``, default
  the band's), unregistered: the query count and Chamfer the band is compared with.
- ``no_coarse_prior`` (``--implicit-no-prior-model``, a network trained with
  ``use_coarse_prior=False``): the whole fine level with that M_I. Its surface is extracted
  **densely** by default (``--no-prior-extraction dense``): the band would give M_P's inside /
  outside beyond it, putting the prior back in; ``band`` extracts it as the full model's.
- ``boundary_2d`` (``--boundary-2d-model``, ``garverse train boundary --no-triplane``): the whole
  fine level with boundaries from pixel-aligned features only (ReEF's).
- ``no_normals`` (``--implicit-no-normals-model``, ``use_normals=False``): the whole fine level with
  an implicit surface that does not see the normal maps (the boundary predictor still does).

An ablation row is printed only when its model is given; without ``--normal-model``,
``--implicit-model`` and ``--boundary-model`` only the coarse row is. An item the fine level cannot
refine (``refine_garment``'s ``ValueError``: empty surface, failed registration) is counted in
``n_failed`` and left out of that row's medians.

    .venv/bin/python benchmarks/bench_fine.py SYNTH_DIR --normal-model N --implicit-model I --boundary-model B
        [--implicit-no-prior-model I0] [--implicit-no-normals-model I1] [--boundary-2d-model B2]
        [--dense] [--limit N] [--categories skirt pant] [--views 1] [--voxel-mm 8] [--band-mm 40]
        [--registration full|quick|refine] [--samples 100000] [--no-prior-extraction dense|band] [--no-body-fill]

The ablation networks are trained by ``garverse train implicit --no-coarse-prior`` /
``--no-normals`` and ``garverse train boundary --no-triplane`` (docs/training.md).

Per category, medians over the test split's items and views (a table, then one JSON line per row):
Chamfer (mm, mean of the two directions, and each direction), normal consistency, F-score @5 / 10 mm
(``geometry.metrics.surface_metrics``, ``--samples`` a side, 100k by default); ``vIoU``: the volumetric IoU of
the hole-capped meshes (``geometry.metrics.volume_iou``), the "IoU" of the paper's Tables 1-3 (its §5 takes
Chamfer, normal consistency and IoU from Mescheder et al. 2019; its Table 3's 69.8 vs 55.4 for the
boundary predictor is this IoU of the final garments, not an IoU of the boundaries); boundary IoU (the template's boundary
loops of the result against M_D's, tubes of 10 mm, ``geometry.metrics.boundary_iou``, as
``bench_coarse.py``); ``curve_biou``: the same for the boundary curves the registration was given
(predicted, or M_P's loop where too few curve points were found); ``field_iou``: the boundary
predictor's cylinder-occupancy IoU TP / (TP + FP + FN) on the item's query pool
(``train.boundary.make_boundary_item``, its first ``num_eval`` points; mean over the category's
boundaries; the ``coarse`` row: M_P's loops' cylinders), the metric ``garverse train boundary``
validates and docs/boundaries.md sets the target on; the amodal silhouette IoU of the hard-rasterised
result against the rendered amodal mask; network queries per garment (``queries``), the grid's
voxels and its longest side in voxels (``grid``), the saving against a dense evaluation of that grid
(``x_grid`` = voxels / queries) and of a 256³ grid (``x256`` = 256³ / queries: a fair comparison
only when ``grid`` is near 256, i.e. ``--voxel-mm`` about the garment's box / 256; at coarser voxels
``x256`` is large for free); seconds per stage of
``refine_garment`` (``t_<stage>_s``: normals, implicit_view, surface, boundaries, registration and
its steps, metrics, total). A final ``summary`` JSON checks issue 9's targets per category: fine
Chamfer <= 0.7 x coarse; boundary IoU >= 0.75 and >= 1.3 x the 2D-only variant's (mesh and field
IoU); NC >= 0.92; >= 10 x fewer queries than a dense 256³ grid (at equal Chamfer: the band's M_I
against the dense one's, with ``--dense``). Timings are wall seconds on a shared machine:
``t_pose_s`` (rebuilding M_P) includes the first rebuild of each body.

Costs (2 shared CPU cores): ``fine`` is ~25 s a garment at the defaults (registration 75-80 %,
docs/reconstruction.md); each ablation as much again; ``--dense`` and the dense ``no_coarse_prior``
compute the coarse prior (distance + winding number, ~27 µs a point) on every voxel, ~1-3 min a
garment at 8 mm. ``--registration quick --voxel-mm 20`` for a quick look.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time

import numpy as np

from _machine import print_machine
from bench_coarse import _nanmedian

#: Row order of the tables (module docstring).
VARIANTS: tuple[str, ...] = ("coarse", "fine", "fine_no_silhouette", "implicit_unregistered", "implicit_dense",
                             "no_coarse_prior", "boundary_2d", "no_normals")
#: Ablation row -> (network kind, config flag that its model must have False).
ABLATION_FLAGS: dict[str, tuple[str, str]] = {"no_coarse_prior": ("implicit", "use_coarse_prior"),
                                              "boundary_2d": ("boundary", "use_triplane"),
                                              "no_normals": ("implicit", "use_normals")}
#: Tube radius of the mesh boundary IoU (as bench_coarse.py).
BOUNDARY_IOU_RADIUS_M = 0.01
#: Seed of the boundary query pool per item (``make_boundary_item``).
POOL_SEED = 0
#: Issue 9's targets.
TARGET_FINE_TO_COARSE_CHAMFER = 0.7
TARGET_BOUNDARY_IOU = 0.75
TARGET_BOUNDARY_IOU_TO_2D = 1.3
TARGET_NC = 0.92
TARGET_QUERY_SAVING = 10.0

#: Table columns: (header, row key, format).
COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("CD mm", "chamfer_mm", "{:.2f}"), ("P>G", "p2g_mm", "{:.2f}"), ("G>P", "g2p_mm", "{:.2f}"),
    ("NC", "nc", "{:.3f}"), ("F@5", "f5", "{:.3f}"), ("F@10", "f10", "{:.3f}"),
    ("vIoU", "volume_iou", "{:.3f}"), ("bIoU", "boundary_iou", "{:.3f}"), ("curve", "curve_biou", "{:.3f}"), ("field", "field_iou", "{:.3f}"),
    ("sil", "silhouette_iou", "{:.3f}"), ("queries", "queries", "{:.0f}"), ("grid", "grid_max", "{:.0f}"),
    ("x grid", "x_grid", "{:.1f}"), ("x256", "x256", "{:.1f}"),
    ("total s", "t_total_s", "{:.1f}"))


def _score(pred, gt, gt_loops: list[np.ndarray], view, loops_of_pred: list[np.ndarray] | None,
           num_samples: int) -> dict:
    """Surface metrics, boundary IoU (``loops_of_pred``: the prediction's boundary loops, None for a
    surface without them) and amodal silhouette IoU of one predicted mesh against M_D."""
    import torch

    from garverse.geometry.iou import mask_iou
    from garverse.geometry.metrics import boundary_iou, surface_metrics, volume_iou
    from garverse.render.soft_silhouette import hard_silhouette

    s = surface_metrics(pred, gt, num_samples)
    try:  # the paper's IoU (§5, Mescheder et al. 2019): volumetric, of the hole-capped meshes
        v_iou = volume_iou(pred, gt)
    except ValueError:  # a mesh whose holes cannot be capped consistently
        v_iou = float("nan")
    b_iou = (boundary_iou(loops_of_pred, gt_loops, radius_m=BOUNDARY_IOU_RADIUS_M) if loops_of_pred is not None
             else float("nan"))
    sil = np.asarray(hard_silhouette(torch.as_tensor(pred.vertices), pred.faces, view.camera))
    return {"chamfer_mm": s.chamfer_mm, "p2g_mm": s.chamfer_pred_to_gt_mm, "g2p_mm": s.chamfer_gt_to_pred_mm,
            "nc": s.normal_consistency, "f5": s.fscore[5.0], "f10": s.fscore[10.0], "volume_iou": v_iou,
            "boundary_iou": b_iou, "silhouette_iou": float(mask_iou(sil, view.mask_amodal))}


def _score_curves(curves: dict[str, np.ndarray], gt_loops: list[np.ndarray]) -> float:
    """Boundary IoU of the registration's target curves (closed through their gaps) against M_D's loops."""
    from garverse.geometry.metrics import boundary_iou

    return boundary_iou(list(curves.values()), gt_loops, radius_m=BOUNDARY_IOU_RADIUS_M)


def _field_iou(predicted: np.ndarray, truth: np.ndarray, num_boundaries: int) -> float:
    """Mean over the first ``num_boundaries`` slots of TP / (TP + FP + FN) of (Q, slots) bool
    occupancies (``train.boundary.iou``: 1 when both are empty)."""
    from garverse.train.boundary import iou

    return float(np.mean([iou(int((p & g).sum()), int((p & ~g).sum()), int((~p & g).sum()))
                          for p, g in zip(predicted.T[:num_boundaries], truth.T[:num_boundaries])]))


def _queries(num_queries: int, grid_shape: tuple[int, int, int]) -> dict:
    """Network queries, the grid's voxels and longest side, and the saving against a dense
    evaluation of the same grid (``x_grid``) and of a 256³ grid (``x256``)."""
    from garverse.recon.fine_surface import DENSE_256_QUERIES

    voxels = int(np.prod(grid_shape))
    q = num_queries if num_queries else float("nan")
    return {"queries": num_queries, "voxels": voxels, "grid_max": max(grid_shape), "x_grid": voxels / q,
            "x256": DENSE_256_QUERIES / q}


def _medians(rows: list[dict]) -> dict:
    """Per key (the union over rows), the median of the finite values (``bench_coarse._nanmedian``)."""
    keys = list(dict.fromkeys(k for r in rows for k in r))
    return {k: _nanmedian([r.get(k, float("nan")) for r in rows]) for k in keys}


def _target(value: float, bound: float, at_most: bool = False) -> dict:
    ok = (value <= bound if at_most else value >= bound) if np.isfinite(value) else None
    return {"value": round(float(value), 4) if np.isfinite(value) else None,
            "target": f"{'<=' if at_most else '>='} {bound}", "met": ok}


def targets(med: dict[str, dict]) -> dict:
    """Issue 9's targets from one category's per-variant medians (``med[variant][key]``)."""
    nan = float("nan")
    fine, coarse = med.get("fine", {}), med.get("coarse", {})
    out = {"fine_to_coarse_chamfer": _target(fine.get("chamfer_mm", nan) / coarse.get("chamfer_mm", nan),
                                             TARGET_FINE_TO_COARSE_CHAMFER, at_most=True),
           "nc": _target(fine.get("nc", nan), TARGET_NC),
           "boundary_iou": _target(fine.get("boundary_iou", nan), TARGET_BOUNDARY_IOU),
           "field_iou": _target(fine.get("field_iou", nan), TARGET_BOUNDARY_IOU),
           "queries_vs_dense_256": {**_target(fine.get("x256", nan), TARGET_QUERY_SAVING),
                                    "grid_max_voxels": fine.get("grid_max"),
                                    "queries_vs_dense_same_grid": fine.get("x_grid")}}
    if "boundary_2d" in med:
        b2 = med["boundary_2d"]
        out["boundary_iou_to_2d"] = _target(fine.get("boundary_iou", nan) / b2.get("boundary_iou", nan),
                                            TARGET_BOUNDARY_IOU_TO_2D)
        out["field_iou_to_2d"] = _target(fine.get("field_iou", nan) / b2.get("field_iou", nan),
                                         TARGET_BOUNDARY_IOU_TO_2D)
    if "implicit_dense" in med:
        band, dense = med.get("implicit_unregistered", {}), med["implicit_dense"]
        out["band_vs_dense"] = {"band_chamfer_mm": band.get("chamfer_mm"), "dense_chamfer_mm": dense["chamfer_mm"],
                                "band_queries": band.get("queries"), "dense_queries": dense["queries"],
                                "dense_grid_max_voxels": dense.get("grid_max")}
    return out


def format_table(category: str, med: dict[str, dict]) -> str:
    """One category's medians as a fixed-width text table, rows in ``med``'s order (:data:`VARIANTS`'
    order, then any other variant, e.g. ``fine_smooth<X>``)."""
    head = ["variant", "n"] + [h for h, _, _ in COLUMNS]
    lines = [[v, f"{m['n']}" + (f"-{m['n_failed']}" if m.get("n_failed") else "")]
             + ["-" if not np.isfinite(m.get(k, float("nan"))) else f.format(m[k]) for _, k, f in COLUMNS]
             for v, m in med.items()]
    width = [max(len(r[j]) for r in [head] + lines) for j in range(len(head))]
    fmt = lambda r: "  ".join(c.ljust(w) if j == 0 else c.rjust(w) for j, (c, w) in enumerate(zip(r, width)))
    return "\n".join([f"== {category} (medians; n-k: k items failed)", fmt(head)] + [fmt(r) for r in lines])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("synth_dir")
    ap.add_argument("--normal-model", default=None,
                    help="garverse train normals checkpoint (each model: a path, or 'shipped' for garverse/assets')")
    ap.add_argument("--implicit-model", default=None, help="garverse train implicit checkpoint")
    ap.add_argument("--boundary-model", default=None, help="garverse train boundary checkpoint")
    ap.add_argument("--implicit-no-prior-model", default=None,
                    help="implicit surface trained with use_coarse_prior=False")
    ap.add_argument("--implicit-no-normals-model", default=None, help="implicit surface trained with use_normals=False")
    ap.add_argument("--boundary-2d-model", default=None, help="garverse train boundary --no-triplane checkpoint")
    ap.add_argument("--no-prior-extraction", choices=("dense", "band"), default="dense",
                    help="the no-prior M_I on every voxel (default) or in the band around M_P")
    ap.add_argument("--no-body-fill", action="store_true",
                    help="M_I from the network alone (default: the true body filled in where M_P encloses it, "
                         "as reconstruct does: recon.fine_surface.worn_on_body)")
    ap.add_argument("--dense", action="store_true", help="also the full network's M_I on a dense grid")
    ap.add_argument("--dense-voxel-mm", type=float, default=None, help="voxel of --dense (default: --voxel-mm)")
    ap.add_argument("--voxel-mm", type=float, default=None, help="marching-cubes voxel (default FineConfig's)")
    ap.add_argument("--band-mm", type=float, default=None, help="band half-width (default FineConfig's)")
    ap.add_argument("--displacement-smoothing", type=float, default=None,
                    help="λ of the low-pass on the registration's displacement (default FineConfig's; 0: off)")
    ap.add_argument("--no-silhouette", action="store_true",
                    help="without the fine level's last step, the silhouette fit (FineConfig.silhouette)")
    ap.add_argument("--registration", choices=("full", "quick", "refine"), default="refine",
                    help="registration schedule (default refine, as FineConfig)")
    ap.add_argument("--views", type=int, default=1, help="views per test item")
    ap.add_argument("--samples", type=int, default=None,
                    help="surface samples a side for Chamfer, NC, F (default geometry.metrics.NUM_SURFACE_SAMPLES)")
    ap.add_argument("--categories", nargs="+", default=None, help="only these categories")
    ap.add_argument("--limit", type=int, default=None, help="the first N test items per category")
    ap.add_argument("--skip", type=int, default=0,
                    help="leave out the first N test items per category (then --limit): choose settings on "
                         "other items than those reported")
    ap.add_argument("--curve-smooth-mm", type=float, nargs="+", default=(),
                    help="extra rows fine_smooth<X>: the fine level with the boundary curves' offsets smoothed "
                         "over X mm of arc (models.boundary.BoundaryCurveConfig.smooth_sigma_m)")
    ap.add_argument("--curve-fill", type=float, default=0.0,
                    help="with --curve-smooth-mm: also rows fine_smooth<X>_fill, every section given a curve point "
                         "(BoundaryCurveConfig.fill_prior_weight = this)")
    args = ap.parse_args()
    main_models = (args.normal_model, args.implicit_model, args.boundary_model)
    ablations = (args.implicit_no_prior_model, args.implicit_no_normals_model, args.boundary_2d_model)
    if (any(main_models) or any(ablations)) and not all(main_models):
        ap.error("--normal-model, --implicit-model and --boundary-model go together (the fine level needs all "
                 "three; an ablation replaces one of them)")
    from garverse.core.compute import configure_threads

    configure_threads()
    print_machine()
    import torch

    from garverse.core.mesh import TriMesh
    from garverse.garment.posing import resolve_collisions
    from garverse.garment.templates import get_template
    from garverse.geometry.metrics import NUM_SURFACE_SAMPLES
    from garverse.models.boundary import OCCUPANCY_THRESHOLD, boundary_slots
    from garverse.models.coarse import DEFAULT_CROP_MARGIN
    from garverse.models.implicit import implicit_view
    from garverse.recon.fine import FineConfig, boundary_inputs, load_fine_models, refine_garment
    from garverse.recon.fine_surface import extract_surface
    from garverse.register.curve_targets import register_to_curves
    from garverse.train.boundary import QuerySampling, make_boundary_item
    from garverse.train.fine_data import BodyCache, cropped_views, open_synthesis, posed_coarse_garment

    args.samples = args.samples or NUM_SURFACE_SAMPLES
    try:
        index, categories = open_synthesis(args.synth_dir, args.categories or ())
    except ValueError as exc:
        ap.error(str(exc))
    smooth = int(index.config.get("skin_smoothing_iterations", 10))
    base = FineConfig(registration=args.registration)
    base = dataclasses.replace(base, voxel_m=base.voxel_m if args.voxel_mm is None else args.voxel_mm / 1000.0,
                               band_m=base.band_m if args.band_mm is None else args.band_mm / 1000.0,
                               silhouette=None if args.no_silhouette else base.silhouette,
                               displacement_smoothing=base.displacement_smoothing if args.displacement_smoothing is None
                               else args.displacement_smoothing)
    dense_voxel_m = base.voxel_m if args.dense_voxel_mm is None else args.dense_voxel_mm / 1000.0
    # variant -> (FineModels, FineConfig) of each refine_garment run
    runs: dict[str, tuple] = {}
    if all(main_models):
        def models(**paths):
            given = dict(zip(("normal_model", "implicit_model", "boundary_model"), main_models))
            return load_fine_models(FineConfig(**{**given, **paths}), register_to_curves)

        runs["fine"] = (models(), base)
        for mm in args.curve_smooth_mm:
            runs[f"fine_smooth{mm:g}"] = (runs["fine"][0], dataclasses.replace(
                base, curves=dataclasses.replace(base.curves, smooth_sigma_m=mm / 1000.0, fill_prior_weight=0.0)))
            if args.curve_fill > 0:
                runs[f"fine_smooth{mm:g}_fill"] = (runs["fine"][0], dataclasses.replace(
                    base, curves=dataclasses.replace(base.curves, smooth_sigma_m=mm / 1000.0,
                                                     fill_prior_weight=args.curve_fill)))
        if args.implicit_no_prior_model:
            runs["no_coarse_prior"] = (models(implicit_model=args.implicit_no_prior_model),
                                       dataclasses.replace(base, band_m=math.inf)
                                       if args.no_prior_extraction == "dense" else base)
        if args.boundary_2d_model:
            runs["boundary_2d"] = (models(boundary_model=args.boundary_2d_model), base)
        if args.implicit_no_normals_model:
            runs["no_normals"] = (models(implicit_model=args.implicit_no_normals_model), base)
        for v, (kind, flag) in ABLATION_FLAGS.items():
            if v in runs and getattr(getattr(runs[v][0], kind).config, flag):
                print(json.dumps({"warning": f"{v}: its {kind} model has {flag}=True (not the ablation)",
                                  "path": runs[v][0].paths[kind]}), flush=True)
    print(json.dumps({"fine_config": {"voxel_m": base.voxel_m, "band_m": base.band_m,
                                      "displacement_smoothing": base.displacement_smoothing,
                                      "registration": base.registration, "dense_voxel_m": dense_voxel_m,
                                      "no_prior_extraction": args.no_prior_extraction},
                      "variants": ["coarse"] + list(runs)}), flush=True)
    sampling = QuerySampling()
    bodies = BodyCache()
    summary = {}
    for cat in categories:
        tmpl = get_template(cat)
        results: dict[str, list[dict]] = {}
        failed: dict[str, int] = {}
        num_b = len(boundary_slots(cat))
        stop = None if args.limit is None else args.skip + args.limit
        for i in index.split[cat].test[args.skip:stop]:
            item_dir = index.item_dir("fine", cat, i)
            item = index.read_item("fine", cat, i)
            t = time.perf_counter()
            coarse = posed_coarse_garment(item, smooth, bodies)
            t_pose = time.perf_counter() - t
            gt = item.garment_posed
            gt_loops = [gt.vertices[b.vertex_indices] for b in tmpl.boundaries]
            coarse_loops = [coarse.vertices[b.vertex_indices] for b in tmpl.boundaries]
            pools = {}  # boundary-model settings -> BoundaryItem (query pool, ground truth, coarse prior)

            def pool(cfg):
                key = (cfg.radius_m, cfg.cube_margin, cfg.num_cloud_points, cfg.proximity_sigma_m)
                if key not in pools:
                    pools[key] = make_boundary_item(item, cfg, sampling, smooth, POOL_SEED, bodies)
                return pools[key]

            for vname, view, _ in cropped_views(item_dir, item.views[:args.views], DEFAULT_CROP_MARGIN):
                where = {"category": cat, "item": int(i), "view": vname}
                row = {**_score(coarse, gt, gt_loops, view, coarse_loops, args.samples), "t_pose_s": t_pose}
                if runs:
                    bitem = pool(runs["fine"][0].boundary.config)
                    row["field_iou"] = _field_iou(bitem.coarse_occupancy[:sampling.num_eval],
                                                  bitem.occupancy[:sampling.num_eval], num_b)
                results.setdefault("coarse", []).append(row)
                vis = view.mask_visible
                amodal = view.mask_amodal | vis
                for variant, (models_v, cfg_v) in runs.items():
                    try:
                        fine = refine_garment(view.image, (vis, amodal), view.camera, coarse, cat, models_v, cfg_v,
                                              None if args.no_body_fill else
                                              TriMesh(item.body_posed.vertices, item.body_posed.faces))
                    except ValueError as exc:
                        print(json.dumps({**where, "variant": variant, "failed": str(exc)}), flush=True)
                        lost = [variant]
                        if variant == "fine":  # its M_I rows go with it
                            lost += ["implicit_unregistered"] + (["implicit_dense"] if args.dense else [])
                        for v in lost:
                            failed[v] = failed.get(v, 0) + 1
                        continue
                    # as reconstruct's fine level (recon.fine.refine_person): pushed out of the body
                    mesh = TriMesh(resolve_collisions(fine.mesh.vertices, item.body_posed.vertices,
                                                      item.body_posed.faces), fine.mesh.faces)
                    timings = {f"t_{k}_s": v for k, v in fine.timings_s.items()}
                    loops = [mesh.vertices[b.vertex_indices] for b in tmpl.boundaries]
                    row = {**_score(mesh, gt, gt_loops, view, loops, args.samples),
                           "curve_biou": _score_curves(fine.curves, gt_loops),
                           "predicted_boundaries": sum(s == "predicted" for s in fine.boundary_sources.values()),
                           **_queries(fine.num_queries, fine.grid_shape), **timings}
                    # the cylinders of the very prediction refine_garment searched (same inputs, same seed)
                    bitem = pool(models_v.boundary.config)
                    inputs = boundary_inputs(models_v.boundary, view.image, vis, amodal, fine.normals_front,
                                             fine.normals_back, view.camera, coarse, coarse_loops, cat,
                                             cfg_v.cloud_seed)
                    with torch.no_grad():
                        q = torch.from_numpy(bitem.query[:sampling.num_eval])[None]
                        pred = (torch.sigmoid(models_v.boundary.model(inputs, q))[0] > OCCUPANCY_THRESHOLD).numpy()
                    row["field_iou"] = _field_iou(pred, bitem.occupancy[:sampling.num_eval], num_b)
                    results.setdefault(variant, []).append(row)
                    if variant != "fine":
                        continue
                    if fine.silhouette is not None:
                        before = TriMesh(resolve_collisions(fine.registered.vertices, item.body_posed.vertices,
                                                            item.body_posed.faces), fine.registered.faces)
                        results.setdefault("fine_no_silhouette", []).append(
                            {**_score(before, gt, gt_loops, view, [before.vertices[b.vertex_indices]
                                                                    for b in tmpl.boundaries], args.samples)})
                    results.setdefault("implicit_unregistered", []).append(
                        {**_score(fine.surface, gt, gt_loops, view, None, args.samples),
                         **_queries(fine.num_queries, fine.grid_shape), "t_surface_s": fine.timings_s["surface"]})
                    if args.dense:
                        imodel, icfg, _ = models_v.implicit
                        t = time.perf_counter()
                        iview = implicit_view(view.image, vis, amodal, fine.normals_front, fine.normals_back,
                                              view.camera, coarse.vertices, icfg)
                        dense = extract_surface(imodel, iview, coarse, band_m=math.inf, voxel_m=dense_voxel_m)
                        t_dense = time.perf_counter() - t
                        if dense.mesh.num_faces == 0:
                            print(json.dumps({**where, "variant": "implicit_dense", "failed": "empty surface"}),
                                  flush=True)
                            failed["implicit_dense"] = failed.get("implicit_dense", 0) + 1
                            continue
                        results.setdefault("implicit_dense", []).append(
                            {**_score(dense.mesh, gt, gt_loops, view, None, args.samples),
                             **_queries(dense.num_queries, dense.grid_shape), "t_surface_s": t_dense})
        med = {}
        for variant in VARIANTS + tuple(v for v in results if v not in VARIANTS):
            rows = results.get(variant, [])
            if rows or failed.get(variant):
                med[variant] = {"n": len(rows), "n_failed": failed.get(variant, 0), **_medians(rows)}
        print(format_table(cat, med), flush=True)
        for variant, m in med.items():
            print(json.dumps({"category": cat, "variant": variant, **m}), flush=True)
        if "fine" in med:
            summary[cat] = targets(med)
    print(json.dumps({"summary": summary}, indent=1))


if __name__ == "__main__":
    main()
