"""Coarse level on the synthetic test split (issue 8's benchmark, the true category and body):
(a) the category's mean garment (the synthesis's PCA model, Eq. 4, at alpha = 0) posed by LBS with
the true body (the LBS-only baseline), and the category's template posed the same way (what
``garverse reconstruct`` starts from without a coarse model); (b) the learned coarse estimate when
``--coarse-model`` is given; (c) each plus the silhouette fit to the view's rendered masks (PCA
coefficients free where a PCA basis is known, placement only for the template), each against the
posed ground truth M_D.

    .venv/bin/python benchmarks/bench_coarse.py SYNTH_DIR [--coarse-model CKPT] [--views 1] [--iterations 40]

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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("synth_dir")
    ap.add_argument("--coarse-model", default=None)
    ap.add_argument("--views", type=int, default=1, help="views per test item")
    ap.add_argument("--iterations", type=int, default=40, help="silhouette-fit iterations")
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

    def score(pred: np.ndarray, gt: TriMesh, tmpl, view) -> dict:
        s = surface_metrics(TriMesh(pred, gt.faces), gt)
        curves_p = [pred[b.vertex_indices] for b in tmpl.boundaries]
        curves_g = [gt.vertices[b.vertex_indices] for b in tmpl.boundaries]
        sil = np.asarray(hard_silhouette(torch.as_tensor(pred), gt.faces, view.camera))
        return {"chamfer_mm": s.chamfer_mm, "p2g_mm": s.chamfer_pred_to_gt_mm, "g2p_mm": s.chamfer_gt_to_pred_mm,
                "nc": s.normal_consistency, "f10": s.fscore[10.0],
                "boundary_iou": boundary_iou(curves_p, curves_g, radius_m=0.01),
                "silhouette_iou": float(mask_iou(sil, view.mask_amodal))}

    manifest = json.loads((Path(args.synth_dir) / MANIFEST).read_text())
    for cat in index.categories:
        tmpl = get_template(cat)
        pca = GarmentPCA.load(Path(args.synth_dir) / pca_file(cat))
        # per-component std of the N style garments the PCA was fitted on: s_k / sqrt(N - 1)
        pca_stds = pca.singular_values / np.sqrt(max(manifest["pca"][cat]["num_garments"] - 1, 1))
        for i in index.split[cat].test:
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
                            "a_template_lbs": (tmpl.mesh.vertices, None)}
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
                    fitted = fit_garment_silhouette(g, alpha, None if alpha is None else basis[name], tr, ctx, mean,
                                                    bone_t, tmpl.mesh.faces, view.camera, view.mask_visible,
                                                    view.mask_amodal, fit_cfg)
                    posed_fit = resolve_collisions(fitted.vertices_world, body_posed, body.faces)
                    results[cat].setdefault(f"c_{name[2:]}_fit", []).append(
                        score(posed_fit, item.garment_posed, tmpl, view))
        for name, rows in results.get(cat, {}).items():
            med = {k: round(statistics.median(r[k] for r in rows), 4) for k in rows[0]}
            print(json.dumps({"category": cat, "variant": name, "n": len(rows), **med}), flush=True)
    summary = {}
    for cat, by in results.items():
        a = statistics.median(r["chamfer_mm"] for r in by["a_mean_lbs"])
        best = min((statistics.median(r["chamfer_mm"] for r in rows), n) for n, rows in by.items())
        summary[cat] = {"a_chamfer_mm": round(a, 2), "best": best[1], "best_chamfer_mm": round(best[0], 2),
                        "ratio_to_a": round(best[0] / a, 3)}
    print(json.dumps({"summary": summary}, indent=1))


if __name__ == "__main__":
    main()
