"""One item of each LOD database (paper §3.1) and of the fine dataset; run in worker processes.

Every function takes the run config, a category, an item index and the output root, derives its
own seed from (seed, database, category, index), writes its item directory atomically and returns
the item's manifest record. Items only read items of *earlier* databases (style -> detail,
deformation -> fine), so the runner schedules them in that order.

Item directories: ``<root>/<database>/<category>/<index:05d>/`` with ``item.json`` written last;
file names, typed records and their writers and readers are the data contract's
(:mod:`garverse.io.layout`, :mod:`garverse.io.synth_items`, docs/data_contract.md).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
import logging
import time
from pathlib import Path

import numpy as np
import torch

from garverse.core.body import BodyParams
from garverse.body.phenotypes import sample_phenotypes
from garverse.core.categories import category_spec
from garverse.core.mesh import TriMesh
from garverse.garment.bodyfit import body_context, mean_body_context
from garverse.garment import compose
from garverse.garment.posing import pose_garment, resolve_collisions, shape_to_body, transfer_to_body
from garverse.garment.program import run_program
from garverse.garment.skinning import transfer_skinning
from garverse.garment.style import style_space
from garverse.garment.templates import get_template, topology
from garverse.io.atomic import atomic_dir
from garverse.io.layout import DEFORMATION_FILES, DETAIL_FILES, FINE_FILES, ITEM_RECORD, STYLE_FILES, item_dir
from garverse.io.mesh_io import read_mesh
from garverse.io.records import read_body_params_file
from garverse.io.synth_items import (DeformationItem, DetailItem, FineItem, FineSources, StyleItem,
                                     read_item_record, write_deformation_item, write_detail_item,
                                     write_fine_item, write_style_item)
from garverse.synth.config import DATABASES, SynthConfig

logger = logging.getLogger(__name__)

def item_seed(config: SynthConfig, database: str, category: str, index: int) -> np.random.SeedSequence:
    """Independent of worker count and scheduling order, and of the order categories are listed in
    (the category's stable class id, not its position)."""
    return np.random.SeedSequence([config.seed, DATABASES.index(database), category_spec(category).class_id, index])


def is_done(root: Path, database: str, category: str, index: int) -> bool:
    return (item_dir(root, database, category, index) / ITEM_RECORD).is_file()


def read_record(root: Path, database: str, category: str, index: int) -> dict:
    return read_item_record(item_dir(root, database, category, index), database)


def _pinned(category: str) -> np.ndarray:
    """Held where the garment rests on the body: an elastic waistband / the neckline seam on the
    shoulders (the template's ``held`` vertices)."""
    return get_template(category).held


def _provenance(ss: np.random.SeedSequence, t0: float, **extra) -> dict:
    """Record fields beside the item's data: its seed, statistics, and wall time so far."""
    return {"seed_entropy": ss.entropy, "spawn_key": list(ss.spawn_key), **extra,
            "wall_time_s": round(time.perf_counter() - t0, 3)}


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
    item = StyleItem(category, index, TriMesh(sim.vertices, faces), TriMesh(prog.vertices, faces),
                     space.as_dict(style))
    with atomic_dir(item_dir(root, "style", category, index)) as tmp:
        return write_style_item(tmp, item, _provenance(ss, t0, sim=_sim_stats(sim)))


def _sim_stats(sim) -> dict:
    return {"num_frames": int(sim.num_frames), "wall_time_s": round(float(sim.wall_time_s), 3),
            "max_stretch": float(sim.max_stretch), "num_inside_body": int(sim.num_inside_body),
            "stretched_edge_fraction": float(sim.stats.get("stretched_edge_fraction", 0.0))}


def load_style(root: Path, category: str, index: int) -> np.ndarray:
    """(V, 3) vertices of style item ``index`` (the draped garment), world metres."""
    return read_mesh(item_dir(root, "style", category, index) / STYLE_FILES.garment).vertices


#: A drape that leaves more than this fraction of the garment's edges stretched or compressed by
#: over 100 % blew up (measured on the train synthesis: a narrow-sleeved top's armpit exploded with
#: 8 % of its edges, flying half a metre; the crumpled cap sleeves of sleeveless dresses reach 2.6 %
#: and stay where they are). Such style items are kept on disk (the database is what was simulated)
#: but not used: no PCA, no fine sample, no detail or deformation pair is made from them.
BLOWN_UP_EDGE_FRACTION = 0.03


def style_blow_up(root: Path, category: str, index: int) -> float:
    """Stretched-edge fraction of style item ``index`` (its record's, or measured on its meshes for
    items written before the record held it)."""
    rec = read_record(root, "style", category, index)
    frac = rec.get("sim", {}).get("stretched_edge_fraction")
    if frac is None:
        from garverse.sim.api import stretched_edge_fraction

        d = item_dir(root, "style", category, index)
        garment, program = read_mesh(d / STYLE_FILES.garment), read_mesh(d / STYLE_FILES.program)
        frac = stretched_edge_fraction(garment.vertices, program.vertices, garment.faces)
    return float(frac)


def usable_styles(config: SynthConfig, root: Path, category: str) -> list[int]:
    """Indices of the category's style items whose drape did not blow up (:data:`BLOWN_UP_EDGE_FRACTION`);
    all of them when fewer than two pass (interpolating styles and a PCA need two)."""
    return list(_usable_styles(str(Path(root).resolve()), category, config.count("style")))


@functools.lru_cache(maxsize=64)
def _usable_styles(root: str, category: str, n: int) -> tuple[int, ...]:
    # Cached per process: every detail, deformation and fine item asks, and a finished style item
    # never changes (the style database is complete before the later ones start).
    ok = [i for i in range(n) if style_blow_up(Path(root), category, i) <= BLOWN_UP_EDGE_FRACTION]
    return tuple(ok if len(ok) >= 2 else range(n))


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
    usable = usable_styles(config, root, category)
    src = usable[int(rng.integers(len(usable)))]
    base = load_style(root, category, src)
    ctx = mean_body_context()
    faces = topology(category).faces
    sim = wrinkle(TriMesh(base, faces), ctx.vertices_rest, ctx.faces, config.wrinkle, rng, pinned=_pinned(category))
    fine = sim.vertices
    coarse = taubin_smooth(fine, faces, config.detail_smoothing_iterations)
    amp = np.linalg.norm(fine - coarse, axis=1)
    item = DetailItem(category, index, TriMesh(coarse, faces), TriMesh(fine, faces), src)
    with atomic_dir(item_dir(root, "detail", category, index)) as tmp:
        return write_detail_item(tmp, item, _provenance(
            ss, t0, detail_amplitude_mm={"mean": float(amp.mean() * 1e3), "max": float(amp.max() * 1e3)},
            sim=_sim_stats(sim)))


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


def make_deformation_item(config: SynthConfig, category: str, index: int, root: Path) -> dict:
    """Garment Deformation database pair (D_T, D_F) with the body's shape and pose: D_T on the
    T-posed shaped body, D_F simulated while the body moves from rest to the target pose."""
    from garverse.body.anny_body import get_body
    from garverse.body.poses import POSE_KINDS, sample_pose
    from garverse.sim.api import deform

    t0 = time.perf_counter()
    ss = item_seed(config, "deformation", category, index)
    rng = np.random.default_rng(ss)
    usable = usable_styles(config, root, category)
    src = usable[int(rng.integers(len(usable)))]
    base = load_style(root, category, src)
    faces = topology(category).faces
    phenotypes = sample_phenotypes(rng, config.phenotypes)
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
    item = DeformationItem(category, index, TriMesh(d_rest, faces), TriMesh(sim.vertices, faces),
                           TriMesh(seq[-1], ctx.faces), params, kind, src)
    with atomic_dir(item_dir(root, "deformation", category, index)) as tmp:
        return write_deformation_item(tmp, item, _provenance(ss, t0, sim=_sim_stats(sim)))


@dataclass(frozen=True, eq=False)
class DeformationContext:
    """What every fine sample drawing one deformation item shares: its body (parameters, rest
    context, bone transforms, posed vertices), its rest garment D_T and offsets T (Eq. 3), and the posed
    companion garments.

    All of it depends only on the deformation item and the run's settings, so one worker computes
    it once per deformation item (:func:`_deformation_context`) rather than once per fine sample
    (a deformation item is drawn by ~1/16 of a category's samples; the companion's skinning
    transfer and push-out were about half of a fine sample's cost).
    """

    body_params: BodyParams
    pose_kind: str
    ctx: object
    bone_transforms: torch.Tensor
    offsets: np.ndarray
    d_rest: np.ndarray
    body_posed: np.ndarray
    others: tuple[TriMesh, ...]


@functools.lru_cache(maxsize=8)
def _deformation_context(root: str, category: str, dfm: int, smooth_iterations: int,
                         with_other_garments: bool) -> DeformationContext:
    # Cached per process: a finished deformation item never changes (the runner completes the
    # deformation database before any fine sample starts), and the result is a pure function of it.
    from garverse.body.anny_body import get_body

    root_p = Path(root)
    faces = topology(category).faces
    fdir = item_dir(root_p, "deformation", category, dfm)
    body_params, body_json = read_body_params_file(fdir / DEFORMATION_FILES.body)
    phenotypes = body_params.phenotypes[0].double().numpy()
    ctx = body_context(phenotypes)
    with torch.no_grad():
        state = get_body().forward(body_params)
    bone_t = state.bone_transforms[0]
    d_rest = read_mesh(fdir / DEFORMATION_FILES.rest).vertices
    d_posed = read_mesh(fdir / DEFORMATION_FILES.posed).vertices
    # D_T's weights: those its source garment got when the database carried it to the shaped body
    # (the weights come from the mean-body garment; the clearance pass there moves no weights).
    d_src = read_record(root_p, "deformation", category, dfm)["source_style"]
    mean = mean_body_context()
    d_weights = transfer_skinning(load_style(root_p, category, d_src), faces, mean.vertices_rest, mean.skin_weights,
                                  smooth_iterations).skin_weights
    offsets = compose.deformation_offsets(d_rest, d_posed, d_weights, bone_t.double().numpy())
    body_posed = state.vertices_posed[0].double().numpy()
    others = []
    companion = category_spec(category).companion if with_other_garments else None
    if companion is not None:
        tmpl = get_template(companion)
        other = pose_garment(tmpl.mesh.vertices, tmpl.mesh.faces, ctx, bone_t, None, smooth_iterations)
        others.append(TriMesh(resolve_collisions(other, body_posed, ctx.faces), tmpl.mesh.faces))
    for a in (offsets, d_rest, body_posed):
        a.setflags(write=False)  # shared by every sample of this worker that draws the item
    return DeformationContext(body_params, body_json["pose_kind"], ctx, bone_t, offsets, d_rest, body_posed,
                              tuple(others))


def make_fine_item(config: SynthConfig, category: str, index: int, root: Path) -> dict:
    """Fine garment M_D (Eqs. 1-3, 7-10) with its T-posed coarse counterpart and paired renders."""
    from garverse.render.cameras import sample_camera
    from garverse.render.views import RenderConfig, render_sample, save_render_set

    t0 = time.perf_counter()
    ss = item_seed(config, "fine", category, index)
    rng = np.random.default_rng(ss)
    faces = topology(category).faces
    usable = usable_styles(config, root, category)
    k = min(config.styles_per_interpolation, len(usable))
    style_ids = sorted(int(usable[i]) for i in rng.choice(len(usable), size=k, replace=False))
    lam = rng.dirichlet(np.ones(k))
    styles = np.stack([load_style(root, category, i) for i in style_ids])
    m_c = compose.interpolate_styles(styles, lam)
    # The style vector of M_C: the same convex combination of its sources' style vectors.
    space = style_space(category)
    style_vec = sum(w * space.from_dict(read_record(root, "style", category, i)["style"]) for w, i in zip(lam, style_ids))

    det = int(rng.integers(config.count("detail")))
    ddir = item_dir(root, "detail", category, det)
    m_l = compose.add_local_detail(m_c, read_mesh(ddir / DETAIL_FILES.coarse).vertices,
                                   read_mesh(ddir / DETAIL_FILES.fine).vertices)

    dfm = int(rng.integers(config.count("deformation")))
    dc = _deformation_context(str(Path(root).resolve()), category, dfm, config.skin_smoothing_iterations,
                              config.with_other_garments)
    offsets, skinning = dc.offsets, None
    if config.deformation_transfer == "nearest":
        shaped, skinning = shape_to_body(m_l, faces, dc.ctx, config.skin_smoothing_iterations)
        offsets = compose.transfer_offsets(shaped, dc.d_rest, faces, dc.offsets)
        offsets = compose.smooth_offsets(offsets, faces, config.transfer_smoothing_iterations)
    m_d = pose_garment(m_l, faces, dc.ctx, dc.bone_transforms, offsets, config.skin_smoothing_iterations, skinning)
    m_d = resolve_collisions(m_d, dc.body_posed, dc.ctx.faces)
    body_params, pose_kind, body_posed, others = dc.body_params, dc.pose_kind, dc.body_posed, list(dc.others)

    garment = TriMesh(m_d, faces)
    body_mesh = TriMesh(body_posed, dc.ctx.faces)
    render_config = RenderConfig(appearance=config.appearance)
    views = tuple(FINE_FILES.view(v) for v in range(config.renders_per_sample))
    item = FineItem(category, index, garment, TriMesh(m_c, faces), TriMesh(m_l, faces), body_mesh, body_params,
                    pose_kind, tuple(others), space.as_dict(style_vec),
                    FineSources(tuple(style_ids), tuple(float(w) for w in lam), det, dfm), views)
    with atomic_dir(item_dir(root, "fine", category, index)) as tmp:
        allv = np.concatenate([body_posed, m_d] + [o.vertices for o in others])
        for view in views:
            cam = sample_camera(rng, allv.min(0), allv.max(0), config.camera, points_world=allv)
            save_render_set(tmp / view, render_sample(garment, body_mesh, others, cam, rng, render_config))
        return write_fine_item(tmp, item, _provenance(ss, t0))


ITEM_FUNCTIONS = {
    "style": make_style_item,
    "detail": make_detail_item,
    "deformation": make_deformation_item,
    "fine": make_fine_item,
}
