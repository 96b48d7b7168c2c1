"""Coarse level on the synthetic test split (issue 8's benchmark, the true category and body):
(a) the category's mean garment (the synthesis's PCA model, Eq. 4, at alpha = 0) posed by LBS with
the true body (the LBS-only baseline), and the category's template posed the same way (what
``garverse reconstruct`` starts from without a coarse model); (b) the learned coarse estimate when
``--coarse-model`` is given; (c) each plus the silhouette fit to the view's rendered masks (PCA
coefficients free where a PCA basis is known, placement only for the template), each against the
posed ground truth M_D.

    .venv/bin/python benchmarks/bench_coarse.py SYNTH_DIR [--coarse-model CKPT] [--views 1] [--iterations 40]
                                                [--estimated]

``--estimated`` adds (a) and (c), and (b) and (c) of the estimator when ``--coarse-model`` is given, with
the **estimated** body, camera, masks and category:
``garverse reconstruct``'s own path (``recon.body_stage.process_photo`` on the rendered image, the
parser's masks and categories, ``recon.reconstruct.reconstruct_person`` with and without the
silhouette fit). Its garment overlapping the rendered target most is scored, whatever its category
(a wrong category is then scored by surface only: boundary IoU needs the same template). The
estimated world frame differs from the true one (depth and scale are ambiguous from one view), so
the prediction is first mapped by the similarity (Procrustes, with scale) that aligns the fitted
body's joints onto the true body's, both in their camera's frame (as PA-MPJPE).

``o_true_coarse_lbs`` is an oracle, the floor of the coarse level: the true T-posed coarse garment M_C
posed by the same LBS (not fitted); what separates it from M_D is the simulated deformation and the
local detail (Eqs. 1-3), which no T-posed garment posed by LBS reaches.

Per category, medians over the test split's items and views: Chamfer (mm, both directions and their
mean), normal consistency, F-score @10 mm, boundary IoU (each named boundary loop's vertices of the
prediction against the ground truth's, radius 10 mm; ``geometry.metrics.boundary_iou``), and the
amodal silhouette IoU of the hard-rasterised prediction against the rendered amodal mask.
"""

from __future__ import annotations

import argparse
import json
import statistics

from pathlib import Path

import numpy as np

from _machine import print_machine


def _nanmedian(values) -> float:
    """Median of the finite values (NaN: a metric that does not apply, e.g. boundary IoU of another
    category's template), NaN when none is."""
    v = [float(x) for x in values if np.isfinite(x)]
    return round(statistics.median(v), 4) if v else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("synth_dir")
    ap.add_argument("--coarse-model", default=None)
    ap.add_argument("--views", type=int, default=1, help="views per test item")
    ap.add_argument("--iterations", type=int, default=40, help="silhouette-fit iterations")
    ap.add_argument("--categories", nargs="+", default=None, help="only these categories")
    ap.add_argument("--limit", type=int, default=None, help="the first N test items per category")
    ap.add_argument("--estimated", action="store_true", help="also with the estimated body, masks and category")
    args = ap.parse_args()
    from garverse.core.compute import configure_threads

    configure_threads()
    print_machine()
    import dataclasses

    import torch

    from garverse.body.anny_body import get_body
    from garverse.core.categories import category_spec
    from garverse.core.mesh import TriMesh
    from garverse.garment.bodyfit import body_context, mean_body_context
    from garverse.garment.posing import pose_garment, resolve_collisions
    from garverse.garment.skinning import transfer_skinning
    from garverse.garment.templates import get_template
    from garverse.garment.pca import GarmentPCA
    from garverse.geometry.iou import mask_iou
    from garverse.io.layout import MANIFEST, pca_file
    from garverse.geometry.metrics import boundary_iou, surface_metrics
    from garverse.io.render_view import read_render_view
    from garverse.io.synth_items import read_synth_index
    from garverse.recon.reconstruct import RECONSTRUCT_FIT, fit_garment_silhouette
    from garverse.render.soft_silhouette import hard_silhouette

    index = read_synth_index(args.synth_dir)
    estimator = None
    if args.coarse_model:
        from garverse.models.coarse import coarse_input, load_coarse_estimator

        estimator = load_coarse_estimator(args.coarse_model)
    fit_cfg = dataclasses.replace(RECONSTRUCT_FIT, iterations=args.iterations)
    body = get_body()
    mean = mean_body_context()
    results: dict[str, dict[str, list[dict]]] = {}

    def score(pred: np.ndarray, gt: TriMesh, tmpl, view, pred_faces=None, same_template: bool = True) -> dict:
        pred_faces = gt.faces if pred_faces is None else pred_faces
        s = surface_metrics(TriMesh(pred, pred_faces), gt)
        if same_template:
            curves_p = [pred[b.vertex_indices] for b in tmpl.boundaries]
            curves_g = [gt.vertices[b.vertex_indices] for b in tmpl.boundaries]
            b_iou = boundary_iou(curves_p, curves_g, radius_m=0.01)
        else:  # another category's template: no boundary correspondence
            b_iou = float("nan")
        sil = np.asarray(hard_silhouette(torch.as_tensor(pred), pred_faces, view.camera))
        return {"chamfer_mm": s.chamfer_mm, "p2g_mm": s.chamfer_pred_to_gt_mm, "g2p_mm": s.chamfer_gt_to_pred_mm,
                "nc": s.normal_consistency, "f10": s.fscore[10.0],
                "boundary_iou": b_iou,
                "silhouette_iou": float(mask_iou(sil, view.mask_amodal))}

    def estimated_variants(view_dir: Path, item, view) -> dict[str, dict]:
        """(a) and (c) through reconstruct's own path on the rendered image (module docstring)."""
        from garverse.geometry.alignment import similarity_from_correspondences
        from garverse.recon.body_stage import BodyStageConfig, process_photo
        from garverse.recon.reconstruct import ReconstructConfig, reconstruct_person
        from bench_body import _joints_camera

        try:
            res = process_photo(view_dir / "image.png", BodyStageConfig())
        except ValueError as exc:
            print(json.dumps({"view": str(view_dir), "estimated": f"failed: {exc}"}), flush=True)
            return {}
        w2c_true = view.camera.world_to_camera
        sim = similarity_from_correspondences(_joints_camera(body, res.fit.params, res.fit.camera.world_to_camera),
                                              _joints_camera(body, item.body, w2c_true))
        c2w = np.linalg.inv(w2c_true)
        out = {}
        variants = [("a_mean_lbs_est", ReconstructConfig(coarse_model=None, silhouette_fit=None)),
                    ("c_mean_lbs_fit_est", ReconstructConfig(coarse_model=None, silhouette_fit=fit_cfg))]
        if args.coarse_model:
            variants += [("b_estimate_est", ReconstructConfig(coarse_model=args.coarse_model, silhouette_fit=None)),
                         ("c_estimate_fit_est", ReconstructConfig(coarse_model=args.coarse_model,
                                                                  silhouette_fit=fit_cfg))]
        for name, cfg in variants:
            rec = reconstruct_person(res, cfg)
            if not rec.garments:
                continue
            best = max(rec.garments, key=lambda g: (res.masks.for_category(g.guess.category, g.guess.region)[0]
                                                     & view.mask_visible).sum())
            w2c = res.fit.camera.world_to_camera
            cam = best.vertices_posed @ w2c[:3, :3].T + w2c[:3, 3]
            world = sim.apply(cam) @ c2w[:3, :3].T + c2w[:3, 3]  # in the true camera's world frame
            row = score(world, item.garment_posed, get_template(item.category), view, best.faces,
                        best.guess.category == item.category)
            out[name] = {**row, "category": best.guess.category}
        return out

    manifest = json.loads((Path(args.synth_dir) / MANIFEST).read_text())
    for cat in args.categories or index.categories:
        tmpl = get_template(cat)
        pca = GarmentPCA.load(Path(args.synth_dir) / pca_file(cat))
        # per-component std of the N style garments the PCA was fitted on: s_k / sqrt(N - 1)
        pca_stds = pca.singular_values / np.sqrt(max(manifest["pca"][cat]["num_garments"] - 1, 1))
        for i in index.split[cat].test[:args.limit]:
            item = index.read_item("fine", cat, i)
            phen = item.body.phenotypes[0].double().numpy()
            ctx = body_context(phen)
            with torch.no_grad():
                state = body.forward(item.body)
            bone_t = state.bone_transforms[0]
            body_posed = state.vertices_posed[0].double().numpy()
            for vdir in item.views[:args.views]:
                view = read_render_view(index.item_dir("fine", cat, i) / vdir)
                variants = {"a_mean_lbs": (pca.mean, np.zeros(pca.num_components)),
                            "a_template_lbs": (tmpl.mesh.vertices, None),
                            "o_true_coarse_lbs": (item.garment_coarse_tpose.vertices, None)}
                if estimator is not None and cat in estimator.config.categories:
                    x = coarse_input(view.image, view.mask_visible, view.mask_amodal, estimator.config.input_size,
                                     estimator.config.crop_margin)
                    with torch.no_grad():
                        alpha = estimator.model(x[None], torch.tensor([category_spec(cat).class_id]))
                    k = estimator.model.pca[cat].components.shape[0]
                    a = alpha[0, :k].double().numpy()
                    variants["b_estimate"] = (estimator.pca_models[cat].decode(a), a)
                    basis = {"b_estimate": (estimator.pca_models[cat],
                                            estimator.model.pca[cat].coefficient_scale.double().numpy())}
                else:
                    basis = {}
                basis["a_mean_lbs"] = (pca, pca_stds)
                for name, (g, alpha) in list(variants.items()):
                    tr = transfer_skinning(g, tmpl.mesh.faces, mean.vertices_rest, mean.skin_weights, 10)
                    posed = resolve_collisions(pose_garment(g, tmpl.mesh.faces, ctx, bone_t, None, 10, tr),
                                               body_posed, body.faces)
                    results.setdefault(cat, {}).setdefault(name, []).append(score(posed, item.garment_posed, tmpl, view))
                    if name.startswith("o_"):  # the oracle is not fitted
                        continue
                    fitted = fit_garment_silhouette(g, alpha, None if alpha is None else basis[name], tr, ctx, mean,
                                                    bone_t, tmpl.mesh.faces, view.camera, view.mask_visible,
                                                    view.mask_amodal, fit_cfg)
                    posed_fit = resolve_collisions(fitted.vertices_world, body_posed, body.faces)
                    results[cat].setdefault(f"c_{name[2:]}_fit", []).append(
                        score(posed_fit, item.garment_posed, tmpl, view))
                if args.estimated:
                    for name, row in estimated_variants(index.item_dir("fine", cat, i) / vdir, item, view).items():
                        results[cat].setdefault(name, []).append(row)
        for name, rows in results.get(cat, {}).items():
            med = {k: _nanmedian([r[k] for r in rows]) for k in rows[0] if k != "category"}
            if "category" in rows[0]:
                med["category_right"] = f"{sum(r['category'] == cat for r in rows)}/{len(rows)}"
            print(json.dumps({"category": cat, "variant": name, "n": len(rows), **med}), flush=True)
    summary = {}
    for cat, by in results.items():
        a = statistics.median(r["chamfer_mm"] for r in by["a_mean_lbs"])
        best = min((statistics.median(r["chamfer_mm"] for r in rows), n) for n, rows in by.items()
                   if not n.endswith("_est") and not n.startswith("o_"))
        summary[cat] = {"a_chamfer_mm": round(a, 2), "best": best[1], "best_chamfer_mm": round(best[0], 2),
                        "ratio_to_a": round(best[0] / a, 3)}
        if "a_mean_lbs_est" in by and "c_mean_lbs_fit_est" in by:
            ae = statistics.median(r["chamfer_mm"] for r in by["a_mean_lbs_est"])
            ce = statistics.median(r["chamfer_mm"] for r in by["c_mean_lbs_fit_est"])
            summary[cat].update({"a_est_chamfer_mm": round(ae, 2), "c_est_chamfer_mm": round(ce, 2),
                                 "est_ratio_c_to_a": round(ce / ae, 3)})
        if "a_mean_lbs_est" in by and "c_estimate_fit_est" in by:
            ce = statistics.median(r["chamfer_mm"] for r in by["c_estimate_fit_est"])
            summary[cat].update({"c_estimate_est_chamfer_mm": round(ce, 2),
                                 "est_ratio_c_estimate_to_a": round(ce / ae, 3)})
    print(json.dumps({"summary": summary}, indent=1))


if __name__ == "__main__":
    main()
