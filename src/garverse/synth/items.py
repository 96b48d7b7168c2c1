"""One item of each LOD database (paper §3.1) and of the fine dataset; run in worker processes.

Every function takes the run config, a category, an item index and the output root, derives its
own seed from (seed, database, category, index), writes its item directory atomically and returns
the item's manifest record. Items only read items of *earlier* databases (style -> detail,
deformation -> fine), so the runner schedules them in that order.

Item directories: ``<root>/<database>/<category>/<index:05d>/`` with ``item.json`` written last.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np
import torch

from garverse.core.body import BodyParams
from garverse.core.categories import CATEGORIES
from garverse.core.mesh import TriMesh
from garverse.garment.bodyfit import BodyContext, body_context, mean_body_context
from garverse.garment.program import enforce_clearance, run_program
from garverse.garment.skinning import SkinningTransfer, transfer_skinning
from garverse.garment.style import style_space
from garverse.garment.templates import get_template, topology
from garverse.io.atomic import atomic_dir, write_json
from garverse.io.mesh_io import read_mesh, write_mesh
from garverse.synth import compose
from garverse.synth.config import DATABASES, SynthConfig

logger = logging.getLogger(__name__)

#: Phenotype ranges of sampled bodies (adults: anny age 0.5 is ~25 years).
PHENOTYPE_RANGES = {
    "gender": (0.0, 1.0), "age": (0.45, 0.9), "muscle": (0.2, 0.8),
    "weight": (0.2, 0.85), "height": (0.15, 0.9), "proportions": (0.3, 0.7),
}
#: Garment of another category worn with each category in the renders (None: worn alone).
COMPANION = {"skirt": "top", "pant": "top", "top": "pant", "coat": "pant", "dress": None}


def item_seed(config: SynthConfig, database: str, category: str, index: int) -> np.random.SeedSequence:
    """Independent of worker count and scheduling order."""
    return np.random.SeedSequence([config.seed, DATABASES.index(database), CATEGORIES.index(category), index])


def item_dir(root: Path, database: str, category: str, index: int) -> Path:
    return Path(root) / database / category / f"{index:05d}"


def is_done(root: Path, database: str, category: str, index: int) -> bool:
    return (item_dir(root, database, category, index) / "item.json").is_file()


def read_record(root: Path, database: str, category: str, index: int) -> dict:
    return json.loads((item_dir(root, database, category, index) / "item.json").read_text())


def _pinned(category: str) -> np.ndarray:
    """The first boundary (waist or neck) is held: an elastic waistband / a collar on the shoulders."""
    return get_template(category).boundaries[0].vertex_indices


def _finish(tmp: Path, record: dict, t0: float) -> dict:
    record["wall_time_s"] = round(time.perf_counter() - t0, 3)
    write_json(tmp / "item.json", record)
    return record


def make_style_item(config: SynthConfig, category: str, index: int, root: Path) -> dict:
    """Garment Style database: a sampled style -> garment program on the mean body -> draped at rest."""
    from garverse.sim.api import drape

    t0 = time.perf_counter()
    ss = item_seed(config, "style", category, index)
    rng = np.random.default_rng(ss)
    ctx = mean_body_context()
    space = style_space(category)
    style = space.sample(rng)
    prog = run_program(topology(category), category, space.as_dict(style), ctx.measurements,
                       ctx.vertices_rest, ctx.faces)
    faces = topology(category).faces
    sim = drape(TriMesh(prog.vertices, faces), ctx.vertices_rest, ctx.faces, _pinned(category), config.drape,
                seed=int(rng.integers(2**31)))
    with atomic_dir(item_dir(root, "style", category, index)) as tmp:
        write_mesh(tmp / "garment.ply", TriMesh(sim.vertices, faces))
        write_mesh(tmp / "program.ply", TriMesh(prog.vertices, faces))
        return _finish(tmp, {
            "database": "style", "category": category, "index": index, "seed_entropy": ss.entropy,
            "spawn_key": list(ss.spawn_key), "style": space.as_dict(style),
            "files": {"garment": "garment.ply", "program": "program.ply"},
            "sim": _sim_stats(sim),
        }, t0)


def _sim_stats(sim) -> dict:
    return {"num_frames": int(sim.num_frames), "wall_time_s": round(float(sim.wall_time_s), 3),
            "max_stretch": float(sim.max_stretch), "num_inside_body": int(sim.num_inside_body)}


def _load_style(root: Path, category: str, index: int) -> np.ndarray:
    return read_mesh(item_dir(root, "style", category, index) / "garment.ply").vertices


def taubin_smooth(vertices: np.ndarray, faces: np.ndarray, iterations: int) -> np.ndarray:
    """Low-pass filter that removes wrinkles without shrinking the garment (trimesh's Taubin)."""
    import trimesh

    mesh = trimesh.Trimesh(np.array(vertices, dtype=np.float64), faces, process=False)
    trimesh.smoothing.filter_taubin(mesh, lamb=0.5, nu=0.53, iterations=iterations)
    return np.asarray(mesh.vertices)


def make_detail_item(config: SynthConfig, category: str, index: int, root: Path) -> dict:
    """Local Detail database pair (L_C, L_F): L_F from a wrinkling simulation of a style garment,
    L_C its Taubin-smoothed counterpart, so L_F - L_C holds only the local folds."""
    from garverse.sim.api import wrinkle

    t0 = time.perf_counter()
    ss = item_seed(config, "detail", category, index)
    rng = np.random.default_rng(ss)
    src = int(rng.integers(config.count("style")))
    base = _load_style(root, category, src)
    ctx = mean_body_context()
    faces = topology(category).faces
    sim = wrinkle(TriMesh(base, faces), ctx.vertices_rest, ctx.faces, config.wrinkle, rng, pinned=_pinned(category))
    fine = sim.vertices
    coarse = taubin_smooth(fine, faces, config.detail_smoothing_iterations)
    with atomic_dir(item_dir(root, "detail", category, index)) as tmp:
        write_mesh(tmp / "coarse.ply", TriMesh(coarse, faces))
        write_mesh(tmp / "fine.ply", TriMesh(fine, faces))
        amp = np.linalg.norm(fine - coarse, axis=1)
        return _finish(tmp, {
            "database": "detail", "category": category, "index": index, "seed_entropy": ss.entropy,
            "spawn_key": list(ss.spawn_key), "source_style": src,
            "files": {"coarse": "coarse.ply", "fine": "fine.ply"},
            "detail_amplitude_mm": {"mean": float(amp.mean() * 1e3), "max": float(amp.max() * 1e3)},
            "sim": _sim_stats(sim),
        }, t0)


def sample_phenotypes(rng: np.random.Generator) -> np.ndarray:
    return np.array([rng.uniform(*PHENOTYPE_RANGES[k]) for k in PHENOTYPE_RANGES])


def _bodies_along_pose(phenotypes: np.ndarray, pose: np.ndarray, num_keyframes: int):
    """Body states at poses s * pose for s in linspace(0, 1, K) (geodesic per bone from rest)."""
    from garverse.body.anny_body import get_body

    body = get_body()
    k = max(2, num_keyframes)
    s = torch.linspace(0.0, 1.0, k, dtype=torch.float32)
    params = BodyParams(torch.as_tensor(phenotypes, dtype=torch.float32).reshape(1, -1).expand(k, -1),
                        s[:, None, None] * torch.as_tensor(pose, dtype=torch.float32)[None],
                        torch.zeros(k, 3))
    with torch.no_grad():
        return body.forward(params)


def transfer_to_body(vertices_mean: np.ndarray, faces: np.ndarray, target: BodyContext,
                     smooth_iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """Carry a garment from the mean body to a shaped rest body (Eq. 8: + w(G) B_s(beta)).

    Returns (garment on the shaped rest body (N, 3), its skinning weights W~ (N, J))."""
    mean = mean_body_context()
    tr = transfer_skinning(vertices_mean, faces, mean.vertices_rest, mean.skin_weights, smooth_iterations)
    shaped = vertices_mean + tr.transfer_displacement(target.vertices_rest - mean.vertices_rest)
    shaped = enforce_clearance(shaped, faces, target.vertices_rest, target.faces, 0.003, rounds=2, smooth=0.2)
    return shaped, tr.skin_weights


def make_deformation_item(config: SynthConfig, category: str, index: int, root: Path) -> dict:
    """Garment Deformation database pair (D_T, D_F) with the body's shape and pose: D_T on the
    T-posed shaped body, D_F simulated while the body moves from rest to the target pose."""
    from garverse.body.anny_body import get_body
    from garverse.body.poses import POSE_KINDS, sample_pose
    from garverse.sim.api import deform

    t0 = time.perf_counter()
    ss = item_seed(config, "deformation", category, index)
    rng = np.random.default_rng(ss)
    src = int(rng.integers(config.count("style")))
    base = _load_style(root, category, src)
    faces = topology(category).faces
    phenotypes = sample_phenotypes(rng)
    kind = POSE_KINDS[int(rng.integers(len(POSE_KINDS)))]
    pose = sample_pose(rng, get_body(), kind)
    ctx = body_context(phenotypes)
    d_rest, weights = transfer_to_body(base, faces, ctx, config.skin_smoothing_iterations)
    states = _bodies_along_pose(phenotypes, pose, config.pose_keyframes)
    seq = states.vertices_posed.double().numpy()
    pinned = _pinned(category)
    from garverse.body.anny_body import lbs

    pin_seq = lbs(torch.as_tensor(d_rest[pinned])[None].expand(len(seq), -1, -1),
                  torch.as_tensor(weights[pinned]), states.bone_transforms.double()).numpy()
    sim = deform(TriMesh(d_rest, faces), seq, ctx.faces, pinned, config.deform,
                 pinned_targets_sequence=pin_seq, seed=int(rng.integers(2**31)))
    params = BodyParams(torch.as_tensor(phenotypes, dtype=torch.float32)[None],
                        torch.as_tensor(pose)[None], torch.zeros(1, 3))
    with atomic_dir(item_dir(root, "deformation", category, index)) as tmp:
        write_mesh(tmp / "rest.ply", TriMesh(d_rest, faces))
        write_mesh(tmp / "posed.ply", TriMesh(sim.vertices, faces))
        write_mesh(tmp / "body_posed.ply", TriMesh(seq[-1], ctx.faces))
        write_json(tmp / "body.json", {**params.to_dict(), "pose_kind": kind})
        return _finish(tmp, {
            "database": "deformation", "category": category, "index": index, "seed_entropy": ss.entropy,
            "spawn_key": list(ss.spawn_key), "source_style": src, "pose_kind": kind,
            "phenotypes": phenotypes.tolist(),
            "files": {"rest": "rest.ply", "posed": "posed.ply", "body_posed": "body_posed.ply", "body": "body.json"},
            "sim": _sim_stats(sim),
        }, t0)


def pose_garment(vertices_mean: np.ndarray, faces: np.ndarray, ctx: BodyContext, bone_transforms: torch.Tensor,
                 offsets: np.ndarray | None, smooth_iterations: int,
                 skinning: SkinningTransfer | None = None) -> np.ndarray:
    """LBS(G + B~_s(beta) + T) of a mean-body garment with weights transferred from the body
    (``skinning``: that transfer when already computed for these vertices)."""
    mean = mean_body_context()
    tr = skinning if skinning is not None else transfer_skinning(vertices_mean, faces, mean.vertices_rest,
                                                                 mean.skin_weights, smooth_iterations)
    shape_disp = tr.transfer_displacement(ctx.vertices_rest - mean.vertices_rest)
    t = np.zeros_like(vertices_mean) if offsets is None else offsets
    return compose.compose_fine(vertices_mean, shape_disp, t, tr.skin_weights, bone_transforms.double().numpy())


def make_fine_item(config: SynthConfig, category: str, index: int, root: Path) -> dict:
    """Fine garment M_D (Eqs. 1-3, 7-10) with its T-posed coarse counterpart and paired renders."""
    from garverse.render.cameras import CameraConfig, sample_camera
    from garverse.render.views import render_sample, save_render_set

    t0 = time.perf_counter()
    ss = item_seed(config, "fine", category, index)
    rng = np.random.default_rng(ss)
    faces = topology(category).faces
    n_style = config.count("style")
    k = min(config.styles_per_interpolation, n_style)
    style_ids = sorted(int(i) for i in rng.choice(n_style, size=k, replace=False))
    lam = rng.dirichlet(np.ones(k))
    styles = np.stack([_load_style(root, category, i) for i in style_ids])
    m_c = compose.interpolate_styles(styles, lam)
    # The style vector of M_C: the same convex combination of its sources' style vectors.
    space = style_space(category)
    style_vec = sum(w * space.from_dict(read_record(root, "style", category, i)["style"]) for w, i in zip(lam, style_ids))

    det = int(rng.integers(config.count("detail")))
    ddir = item_dir(root, "detail", category, det)
    m_l = compose.add_local_detail(m_c, read_mesh(ddir / "coarse.ply").vertices, read_mesh(ddir / "fine.ply").vertices)

    dfm = int(rng.integers(config.count("deformation")))
    fdir = item_dir(root, "deformation", category, dfm)
    body_json = json.loads((fdir / "body.json").read_text())
    body_params = BodyParams.from_dict(body_json)
    pose_kind = body_json["pose_kind"]
    phenotypes = body_params.phenotypes[0].double().numpy()
    ctx = body_context(phenotypes)
    from garverse.body.anny_body import get_body

    with torch.no_grad():
        state = get_body().forward(body_params)
    bone_t = state.bone_transforms[0]
    d_rest = read_mesh(fdir / "rest.ply").vertices
    d_posed = read_mesh(fdir / "posed.ply").vertices
    # D_T's weights: those its source garment got when the database carried it to the shaped body
    # (the weights come from the mean-body garment; the clearance pass there moves no weights).
    d_src = read_record(root, "deformation", category, dfm)["source_style"]
    mean = mean_body_context()
    d_weights = transfer_skinning(_load_style(root, category, d_src), faces, mean.vertices_rest, mean.skin_weights,
                                  config.skin_smoothing_iterations).skin_weights
    offsets = compose.deformation_offsets(d_rest, d_posed, d_weights, bone_t.double().numpy())
    body_posed = state.vertices_posed[0].double().numpy()
    m_d = pose_garment(m_l, faces, ctx, bone_t, offsets, config.skin_smoothing_iterations)
    m_d = compose.resolve_collisions(m_d, body_posed, ctx.faces)

    others = []
    companion = COMPANION[category] if config.with_other_garments else None
    if companion is not None:
        tmpl = get_template(companion)
        other = pose_garment(tmpl.mesh.vertices, tmpl.mesh.faces, ctx, bone_t, None, config.skin_smoothing_iterations)
        others.append(TriMesh(compose.resolve_collisions(other, body_posed, ctx.faces), tmpl.mesh.faces))

    garment = TriMesh(m_d, faces)
    body_mesh = TriMesh(body_posed, ctx.faces)
    cam_cfg = CameraConfig(width=config.image_size, height=config.image_size)
    with atomic_dir(item_dir(root, "fine", category, index)) as tmp:
        write_mesh(tmp / "garment_posed.ply", garment)
        write_mesh(tmp / "garment_coarse_tpose.ply", TriMesh(m_c, faces))
        write_mesh(tmp / "garment_fine_tpose.ply", TriMesh(m_l, faces))
        write_mesh(tmp / "body_posed.ply", body_mesh)
        for j, o in enumerate(others):
            write_mesh(tmp / f"other_{j}.ply", o)
        write_json(tmp / "body.json", {**body_params.to_dict(), "pose_kind": pose_kind})
        renders = []
        allv = np.concatenate([body_posed, m_d] + [o.vertices for o in others])
        for v in range(config.renders_per_sample):
            cam = sample_camera(rng, allv.min(0), allv.max(0), cam_cfg, points_world=allv)
            rs = render_sample(garment, body_mesh, others, cam, rng)
            files = save_render_set(tmp / "renders" / f"view_{v:02d}", rs)
            renders.append({"dir": f"renders/view_{v:02d}", "files": files})
        return _finish(tmp, {
            "database": "fine", "category": category, "index": index, "seed_entropy": ss.entropy,
            "spawn_key": list(ss.spawn_key),
            "sources": {"style": style_ids, "style_weights": lam.tolist(), "detail": det, "deformation": dfm},
            "style": space.as_dict(style_vec),
            "pose_kind": pose_kind, "phenotypes": phenotypes.tolist(),
            "files": {"garment_posed": "garment_posed.ply", "garment_coarse_tpose": "garment_coarse_tpose.ply",
                      "garment_fine_tpose": "garment_fine_tpose.ply", "body_posed": "body_posed.ply",
                      "body": "body.json", "others": [f"other_{j}.ply" for j in range(len(others))]},
            "renders": renders,
        }, t0)


ITEM_FUNCTIONS = {
    "style": make_style_item,
    "detail": make_detail_item,
    "deformation": make_deformation_item,
    "fine": make_fine_item,
}
