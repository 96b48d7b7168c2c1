"""Garment programs: style vector + rest-pose body -> vertex positions of a category's template.

One code path for all categories. Each lattice vertex of the panel layout
(``garverse.garment.layouts``) gets a position from its region's section formula:

- torso / skirt rows: an ellipse around the body's horizontal section at the row's height, plus
  ease and flare (front panel on the -Y half, back panel on the +Y half; side seams at the ends);
- sleeve / leg rows: an ellipse around the limb axis, perpendicular to it, plus ease;
- junctions (the yoke over the shoulders, the armpits, the crotch) are left free and filled by a
  biharmonic interpolation of their surroundings (minimise ||L x||^2 with the uniform Laplacian),
  which joins the tubes smoothly without hand-made blending;
- finally every vertex keeps a clearance from the body (pushed out along the closest body normal)
  with light Laplacian smoothing in between, so no vertex ends inside the body.

This plays the role of the artists' "deform the category template to the reference" step of
GarVerseLOD §3.1; the coarse garments it makes are then draped by the cloth simulator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from garverse.garment.layout import FRONT, PanelTopology
from garverse.core.categories import LayoutDims, TeeProgram, category_spec
from garverse.garment.measure import BodyMeasurements, Limb, section_frame
from garverse.geometry.topology import uniform_laplacian

#: Minimum garment-body clearance after the program [m].
CLEARANCE_M = 0.004


@dataclass(frozen=True)
class ProgramResult:
    """Positions (V, 3) float64 world metres, and which vertices came from the biharmonic fill."""

    vertices: np.ndarray
    is_free: np.ndarray


def _ellipse(cx, cy, ax, ay, phi, side):
    """Point on the ellipse at angle phi in [-pi/2, pi/2]; front half at -Y, back at +Y."""
    sign = np.where(side == FRONT, -1.0, 1.0)
    return cx + ax * np.sin(phi), cy + sign * ay * np.cos(phi)


def _running_max_below(z: np.ndarray, values: np.ndarray, z_top: float) -> np.ndarray:
    """For each height z_i, max of ``values`` over heights in [z_i, z_top] (garments hang straight)."""
    order = np.argsort(-z)
    out = np.empty_like(values)
    cur = -np.inf
    for i in order:
        if z[i] <= z_top:
            cur = max(cur, values[i])
            out[i] = cur
        else:
            out[i] = values[i]
    return out


def _torso_sections(m: BodyMeasurements, z: np.ndarray, ease: float, z_hang: float, flare: float,
                    z_flare: float, hang: float) -> np.ndarray:
    """(N, 4) garment ellipses at heights z: body section + ease, hanging straight below ``z_hang``
    (blend factor ``hang``), flaring by ``flare`` metres per metre below ``z_flare``."""
    zq = np.unique(np.round(z, 5))
    sec = m.section(zq)
    for k in (2, 3):
        straight = _running_max_below(zq, sec[:, k], z_hang)
        sec[:, k] = sec[:, k] + hang * (straight - sec[:, k])
    sec[:, 2:] += ease
    drop = np.clip(z_flare - zq, 0.0, None)
    sec[:, 2:] += flare * drop[:, None]
    idx = np.searchsorted(zq, np.round(z, 5))
    return sec[idx]


def _limb_ring(limb: Limb, t: np.ndarray, psi: np.ndarray, side: np.ndarray, ease: np.ndarray,
               hang: float | np.ndarray = 0.0) -> np.ndarray:
    """Points on ellipses around the limb axis at arc lengths t, angle psi in [-pi/2, pi/2]:
    psi = +pi/2 is the top/outer seam line, -pi/2 the under/inner seam; front half toward -Y.
    ``hang`` in [0, 1] blends the limb's half-widths toward their running maximum from the root, so
    loose sleeves and trouser legs fall straight instead of following the calf and forearm."""
    a = limb.point(t)
    d = limb.direction(t)
    e_side, e_front = section_frame(d)
    hw = limb.half_widths(t)
    hang = np.broadcast_to(np.asarray(hang, dtype=np.float64), t.shape)
    if (hang > 0).any():
        order = np.argsort(t)
        straight = np.maximum.accumulate(hw[order], axis=0)
        hw_sorted = hw[order] + hang[order][:, None] * (straight - hw[order])
        hw = np.empty_like(hw)
        hw[order] = hw_sorted
    hw = hw + ease[:, None]
    sign = np.where(side == FRONT, 1.0, -1.0)
    return a + (hw[:, 0] * np.sin(psi))[:, None] * e_side + (sign * hw[:, 1] * np.cos(psi))[:, None] * e_front


def _arm_top_sign(limb: Limb) -> float:
    """+1 if the limb's e_side points upward (left arm in the A-pose), else -1 (right arm)."""
    e_side, _ = section_frame(limb.direction(np.array([0.05])))
    return 1.0 if e_side[0, 2] > 0 else -1.0


def _height(m: BodyMeasurements, anchor: tuple[str, float]) -> float:
    """z_<name> + offset [m] of an anchor ``(name, offset)`` of a category's program constants."""
    return getattr(m, f"z_{anchor[0]}") + anchor[1]


#: Gap between two layers of cloth the program puts on top of each other (overlapping fronts, a
#: folded collar) [m]: more than the simulator's self-contact thickness (Style3D: 2 x 3 mm), or its
#: first step pushes the layers apart violently (measured: an 8 cm overlap 1.6 mm apart diverged).
LAYER_GAP_M = 0.008


def separate_layers(vertices: np.ndarray, faces: np.ndarray, outer: np.ndarray, inner: np.ndarray,
                    away: np.ndarray, gap: float = LAYER_GAP_M, rounds: int = 3) -> np.ndarray:
    """Move the ``outer`` vertices out along the ``inner`` layer's normals until each is at least
    ``gap`` above it (where it lies over it: its nearest inner vertex within 3 gaps, measured along
    that vertex's normal). ``away``: (len(inner), 3) directions away from the body at the inner
    vertices; normals are turned to agree with them (a folded lapel's faces point inward). A
    projection onto the inner layer's offset surface, so the push varies continuously; a few rounds
    settle it where the inner layer curves."""
    from scipy.spatial import cKDTree

    from garverse.geometry.normals import vertex_normals

    v = np.array(vertices, dtype=np.float64)
    normals = vertex_normals(v, faces)[inner]
    normals *= np.where(np.einsum("ij,ij->i", normals, away) < 0, -1.0, 1.0)[:, None]
    tree = cKDTree(v[inner])
    for _ in range(rounds):
        dist, j = tree.query(v[outer])
        height = np.einsum("ij,ij->i", v[outer] - v[inner][j], normals[j])
        push = np.clip(gap - height, 0.0, None) * (dist < 3.0 * gap)
        if not push.any():
            break
        v[outer] += push[:, None] * normals[j]
    return v


def _front_halves(topo: PanelTopology, side: np.ndarray, c: np.ndarray, c_mid: float) -> tuple[np.ndarray, np.ndarray]:
    """(left, right) masks of the front panel's halves of a front opening (the cut's copies go with
    their half); both all-False for a garment without one."""
    if topo.cut_side is None or not (topo.cut_side != 0).any():
        z = np.zeros(len(side), dtype=bool)
        return z, z
    cut = topo.cut_side
    front = side == FRONT
    return front & ((c > c_mid) | (cut > 0)), front & ((c < c_mid) | (cut < 0))


def _open_front_angle(phi: np.ndarray, left: np.ndarray, right: np.ndarray, delta: np.ndarray,
                      centre: float, quarter: float) -> np.ndarray:
    """Remap angles of the two front halves so that each edge sits ``delta`` past the front centre
    ``centre`` (``delta`` > 0: the fronts overlap; < 0: a gap between them), keeping the side seams
    (``centre`` +- ``quarter``) in place. Angles increase toward the left half."""
    out = phi.copy()
    span = (quarter + delta) / quarter
    out[left] = centre + quarter - (centre + quarter - phi[left]) * span[left]
    out[right] = centre - quarter + (phi[right] - centre + quarter) * span[right]
    return out


def _collar(pos: np.ndarray, topo: PanelTopology, dims: LayoutDims, m: BodyMeasurements, s: dict,
            neck_centre_y: float) -> np.ndarray:
    """Positions of the collar band's rows above the neckline row (already placed in ``pos``).

    The band rises from the neckline as a stand of height ``L (1 - 0.55 fold)`` leaning toward the
    neck, then (``fold`` > 0) falls back down and outward over it, a layer gap away:
    ``collar_fold`` 0 is a stand collar, 1 a shirt collar whose fall (55 % of the band) covers its
    stand; ``collar_height`` L is the band's whole width (a 1 cm binding when there is no collar)."""
    lat = topo.vertex_lattice
    body_rows, cr = dims.torso_rows + dims.yoke_rows, dims.collar_rows
    cut = topo.cut_side if topo.cut_side is not None else np.zeros(len(lat), np.int8)
    index = {(int(a), int(b), int(k), int(q)): i for i, ((a, b, k), q) in enumerate(zip(lat, cut))}
    length, fold = s.get("collar_height", 0.01), s.get("collar_fold", 0.0)
    stand = length * (1.0 - 0.55 * fold)
    up = np.array([0.0, 0.0, 1.0])
    out = pos.copy()
    for i in np.flatnonzero(lat[:, 1] > body_rows):
        side_i, r_i, c_i = (int(x) for x in lat[i])
        base = pos[index[(side_i, body_rows, c_i, int(cut[i]))]]
        o = np.array([base[0], base[1] - neck_centre_y, 0.0])
        o /= max(np.linalg.norm(o), 1e-9)
        lean = up - 0.15 * o
        lean /= np.linalg.norm(lean)
        u = length * (r_i - body_rows) / cr
        if u <= stand:
            out[i] = base + u * lean
        else:
            fall = u - stand
            out[i] = base + stand * lean + fall * (0.6 * o - 0.8 * up) + min(1.0, fall / 0.01) * LAYER_GAP_M * o
    return out


def _fold_lapels(pos: np.ndarray, topo: PanelTopology, dims: LayoutDims, m: BodyMeasurements, s: dict,
                 normals: np.ndarray) -> np.ndarray:
    """Fold each front's edge strip back over its panel above the break point (the lapels, revers).

    On every lattice row of a front half between the break (a third of the way from the waist to
    the chest) and the neckline seam, the vertices closer to the front edge than the lapel's width
    ``w`` (along the row, growing linearly from 0 at the break to ``lapel_width`` at the seam) are
    reflected about the fold line at ``w``: the vertex at arc distance ``d`` from the edge goes to
    the row's point at ``2 w - d``, a layer gap out along that point's normal (reached 2.5 cm from
    the fold, smoothly, so the crease stays continuous). The collar band is rebuilt on the folded seam."""
    width = s.get("lapel_width", 0.0)
    lat = topo.vertex_lattice
    side, r, c = lat[:, 0], lat[:, 1], lat[:, 2]
    body_rows = dims.torso_rows + dims.yoke_rows
    c_mid = dims.sleeve_cols + dims.torso_cols // 2
    left, right = _front_halves(topo, side, c.astype(float), float(c_mid))
    z_break = m.z_waist + (m.z_chest - m.z_waist) / 3.0
    out = pos.copy()
    for half, step in ((left, 1), (right, -1)):
        edge_rows = {int(rr): i for i, rr in zip(np.flatnonzero(half & (topo.cut_side != 0)), r[half & (topo.cut_side != 0)])}
        z_top = pos[edge_rows[body_rows], 2]
        for row in range(body_rows + 1):
            sel = np.flatnonzero(half & (r == row) & (topo.cut_side == 0))
            if row not in edge_rows or not len(sel):
                continue
            idx = np.concatenate([[edge_rows[row]], sel[np.argsort(step * (c[sel] - c_mid))]])
            w = width * np.clip((pos[idx[0], 2] - z_break) / max(z_top - z_break, 1e-6), 0.0, 1.0)
            if w <= 1e-4:
                continue
            p = pos[idx]
            arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
            fold = arc < w
            if arc[-1] <= 2 * w:
                continue  # a row too short to fold (never at these sizes)
            target = 2 * w - arc[fold]
            q = np.stack([np.interp(target, arc, p[:, k]) for k in range(3)], axis=1)
            n = np.stack([np.interp(target, arc, normals[idx, k]) for k in range(3)], axis=1)
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
            ramp = np.clip((w - arc[fold]) / 0.025, 0.0, 1.0)
            lift = LAYER_GAP_M * ramp * ramp * (3.0 - 2.0 * ramp)  # smoothstep: a soft crease
            out[idx[fold]] = q + lift[:, None] * n
    return out


def _tee_targets(topo: PanelTopology, dims: LayoutDims, m: BodyMeasurements, s: dict, prog: TeeProgram):
    lat = topo.vertex_lattice
    side, r, c = lat[:, 0], lat[:, 1].astype(float), lat[:, 2].astype(float)
    tr, yr, tc, sc, nc = dims.torso_rows, dims.yoke_rows, dims.torso_cols, dims.sleeve_cols, dims.neck_cols
    rows = tr + yr  # the neckline row (the collar band, if any, stands above it)
    pos = np.zeros((len(lat), 3))
    fixed = np.zeros(len(lat), dtype=bool)
    left, right = _front_halves(topo, side, c, sc + tc / 2)
    overlap = s.get("front_overlap", 0.0)

    z_short, z_long = _height(m, prog.hem_short), _height(m, prog.hem_long)
    z_hem = z_short + s["length"] * (z_long - z_short)
    flare, hang = (s["flare"] if prog.has_flare else 0.0), prog.hang
    ease = s["ease"]
    z_arm = m.z_armpit

    # Torso rows: ellipses around the body's sections.
    torso = (c >= sc) & (c <= sc + tc) & (r <= tr)
    z = z_hem + (z_arm - z_hem) * (r[torso] / tr)
    # Tops and coats hang straight from the chest (blend ``hang``); dresses follow the body to the
    # hips, then hang. Below the hips every garment clears both legs.
    z_hang = getattr(m, f"z_{prog.hang_from}")
    sec_fit = _torso_sections(m, z, ease, z_hang, flare, m.z_hip, 0.0)
    sec_hang = _torso_sections(m, z, ease, z_hang, flare, m.z_hip, 1.0)
    w = np.maximum(hang, np.clip((m.z_hip + 0.02 - z) / 0.1, 0.0, 1.0))[:, None]
    sec = sec_fit + w * (sec_hang - sec_fit)
    phi = np.pi * ((c[torso] - sc) / tc - 0.5)
    if left.any():
        # An open front: each front's edge ends overlap / 2 (arc length) past the centre line (the
        # left front is moved over the right one at the end, :func:`separate_layers`).
        delta = 0.5 * overlap / sec[:, 2]
        phi = _open_front_angle(phi, left[torso], right[torso], delta, 0.0, np.pi / 2)
    x, y = _ellipse(sec[:, 0], sec[:, 1], sec[:, 2], sec[:, 3], phi, side[torso])
    pos[torso] = np.stack([x, y, z], axis=1)
    fixed[torso] = True

    # Sleeves: rings around the arm axis, from the armhole (t = 0) to the cuff.
    sleeve_len = max(s["sleeve_length"] * m.arm_L.length, 0.015)
    sleeve_ease = np.float64(0.008 + 0.045 * s["sleeve_width"]) + 0.3 * ease
    for limb, cols_from_armhole in ((m.arm_L, c - (sc + tc)), (m.arm_R, sc - c)):
        sel = (cols_from_armhole >= 0) & (r >= tr) & (r <= rows)
        t = sleeve_len * cols_from_armhole[sel] / sc
        psi = _arm_top_sign(limb) * np.pi * ((r[sel] - tr) / yr - 0.5)
        # A tapered sleeve keeps its width at the armhole and narrows toward the cuff.
        keep = 1.0 - prog.sleeve_taper * cols_from_armhole[sel] / sc
        pos[sel] = _limb_ring(limb, t, psi, side[sel], sleeve_ease * keep, hang=s["sleeve_width"] * keep)
        fixed[sel] = True

    # Shoulder line and neckline (top row of the yoke).
    w_neck = m.neck_radius + 0.01 + s["neck_width"]
    neck0, neck1 = sc + (tc - nc) // 2, sc + (tc + nc) // 2
    z_nb = m.z_neck_base - 0.01
    top = (r == rows) & (c >= sc) & (c <= sc + tc)
    sec_nb = m.section(np.array([z_nb]))[0]
    for limb, c_arm, c_neck, x_neck in ((m.arm_R, sc, neck0, -w_neck), (m.arm_L, sc + tc, neck1, w_neck)):
        lo, hi = min(c_arm, c_neck), max(c_arm, c_neck)
        sel = top & (c >= lo) & (c <= hi)
        arm_top = _limb_ring(limb, np.zeros(1), np.array([_arm_top_sign(limb) * np.pi / 2]),
                             np.array([FRONT]), np.array([sleeve_ease]))[0]
        neck_pt = np.array([x_neck, sec_nb[1], z_nb])
        w = (c[sel] - c_arm) / (c_neck - c_arm)
        pos[sel] = (1 - w)[:, None] * arm_top + w[:, None] * neck_pt
        # Lift the middle of the seam over the trapezius so it does not cut the shoulder.
        pos[sel, 2] += 0.02 * np.sin(np.pi * w)
        fixed[sel] = True
    neck = top & (c > neck0) & (c < neck1)
    theta = np.pi * (c[neck] - neck0) / (neck1 - neck0)
    if left.any():
        delta_n = np.full(neck.sum(), 0.5 * overlap / w_neck)
        theta = _open_front_angle(theta, left[neck], right[neck], delta_n, np.pi / 2, np.pi / 2)
    depth = np.where(side[neck] == FRONT, s["neck_depth"] + 0.005, 0.015)
    xn = -w_neck * np.cos(theta)
    zn = z_nb - depth * np.sin(np.clip(theta, 0.0, np.pi))
    secn = m.section(zn)
    half_depth = secn[:, 3] * np.sqrt(np.clip(1.0 - ((xn - secn[:, 0]) / (secn[:, 2] + 1e-6)) ** 2, 0.0, 1.0))
    yn = secn[:, 1] + np.where(side[neck] == FRONT, -1.0, 1.0) * (half_depth + 0.5 * ease + CLEARANCE_M)
    pos[neck] = np.stack([xn, yn, zn], axis=1)
    fixed[neck] = True
    if dims.collar_rows:
        collar = r > rows
        pos[collar] = _collar(pos, topo, dims, m, s, float(sec_nb[1]))[collar]
        fixed[collar] = True

    # Free junctions: the yoke, the top of the side seams, the sleeve columns next to the armhole.
    yoke = (r > tr) & (r < rows) & (c > sc) & (c < sc + tc)
    near_side = (r > tr - 4) & (r <= rows) & ((np.abs(c - sc) <= 4) | (np.abs(c - (sc + tc)) <= 4)) \
        & (c >= sc) & (c <= sc + tc)
    fixed[yoke | near_side] = False
    armhole_cols = (r >= tr) & (r <= rows) & ((c == sc) | (c == sc + tc))
    fixed[armhole_cols] = True
    return pos, fixed


def _tube_targets(topo: PanelTopology, dims: LayoutDims, m: BodyMeasurements, s: dict):
    lat = topo.vertex_lattice
    side, r, c = lat[:, 0], lat[:, 1].astype(float), lat[:, 2].astype(float)
    z_top = (m.z_hip + 0.08) + s["rise"] * (m.z_waist - (m.z_hip + 0.08))
    z_hem = (m.z_crotch - 0.04) + s["length"] * ((m.z_ankle - 0.03) - (m.z_crotch - 0.04))
    z = z_hem + (z_top - z_hem) * r / dims.rows
    sec = _torso_sections(m, z, s["ease"], z_top, s["flare"], z_top, 1.0)
    phi = np.pi * (c / dims.cols - 0.5)
    x, y = _ellipse(sec[:, 0], sec[:, 1], sec[:, 2], sec[:, 3], phi, side)
    return np.stack([x, y, z], axis=1), np.ones(len(lat), dtype=bool)


def _trousers_targets(topo: PanelTopology, dims: LayoutDims, m: BodyMeasurements, s: dict):
    lat = topo.vertex_lattice
    side, r, c = lat[:, 0], lat[:, 1].astype(float), lat[:, 2].astype(float)
    leg, band, lc, gap = dims.leg_rows, dims.band_rows, dims.leg_cols, dims.gap_cols
    cols = 2 * lc + gap
    pos = np.zeros((len(lat), 3))
    fixed = np.zeros(len(lat), dtype=bool)

    z_top = (m.z_hip + 0.08) + s["rise"] * (m.z_waist - (m.z_hip + 0.08))
    z_crotch = m.z_crotch - 0.025
    bsel = r >= leg
    z = z_crotch + (z_top - z_crotch) * (r[bsel] - leg) / band
    sec = _torso_sections(m, z, s["ease"], z_top, 0.0, z_top, 0.6)
    phi = np.pi * (c[bsel] / cols - 0.5)
    x, y = _ellipse(sec[:, 0], sec[:, 1], sec[:, 2], sec[:, 3], phi, side[bsel])
    pos[bsel] = np.stack([x, y, z], axis=1)
    fixed[bsel] = True

    leg_ease_base = 0.005 + 0.075 * s["leg_width"] + 0.5 * s["ease"]
    for limb, lsel, u, inner_sign in (
        (m.leg_R, (c <= lc) & (r <= leg), c / lc, -1.0),
        (m.leg_L, (c >= lc + gap) & (r <= leg), (c - lc - gap) / lc, 1.0),
    ):
        # Arc length of the crotch height along this leg's axis.
        t_crotch = float(np.interp(-z_crotch, -limb.points[:, 2], limb.lengths))
        # Full length ends 6 cm above the ankle joint: below it the leg's section takes in the heel.
        t_hem = t_crotch + 0.06 + s["leg_length"] * (limb.length - 0.06 - t_crotch - 0.06)
        t = t_hem + (t_crotch - t_hem) * r[lsel] / leg
        t_knee = float(limb.lengths[1])
        bell = 0.08 * s["flare"] * np.clip((t - t_knee) / max(limb.length - t_knee, 1e-3), 0.0, 1.0)
        psi = np.pi * (u[lsel] - 0.5)
        p = _limb_ring(limb, t, psi, side[lsel], leg_ease_base + bell, hang=s["leg_width"])
        # The two legs must not cross the midline (that would make the legs intersect).
        p[:, 0] = inner_sign * np.maximum(inner_sign * p[:, 0], 0.006)
        pos[lsel] = p
        fixed[lsel] = True
    crotch = (r >= leg - 6) & (r <= leg + 4)
    fixed[crotch] = False
    return pos, fixed


def biharmonic_fill(faces: np.ndarray, positions: np.ndarray, fixed: np.ndarray) -> np.ndarray:
    """Replace free vertices by the minimiser of ||L x||^2 (uniform Laplacian) with fixed ones held."""
    n = len(positions)
    free = ~fixed
    if not free.any():
        return positions.copy()
    lap = uniform_laplacian(faces, n)
    q = (lap.T @ lap).tocsr()
    qff = q[free][:, free]
    qfc = q[free][:, fixed]
    rhs = -(qfc @ positions[fixed])
    solve = spla.factorized(sp.csc_matrix(qff))
    out = positions.copy()
    out[free] = np.stack([solve(rhs[:, k]) for k in range(3)], axis=1)
    return out


def enforce_clearance(vertices: np.ndarray, faces: np.ndarray, body_vertices: np.ndarray,
                      body_faces: np.ndarray, clearance: float, rounds: int = 4,
                      smooth: float = 0.3, pinned: np.ndarray | None = None) -> np.ndarray:
    """Alternate 'push every vertex closer than ``clearance`` (or inside) out along the closest body
    face normal' with one step of Laplacian smoothing, ending with a push. Returns new positions."""
    from garverse.geometry.collision import push_out_of_body

    lap = uniform_laplacian(faces, len(vertices))
    x = np.array(vertices, dtype=np.float64)
    for k in range(rounds + 1):
        x = push_out_of_body(x, body_vertices, body_faces, clearance, max_rounds=1, clearance=clearance)
        if k == rounds:
            break
        step = -(lap @ x)
        if pinned is not None:
            step[pinned] = 0.0
        x = x + smooth * step
    return x


def run_program(topo: PanelTopology, category: str, style: dict[str, float], m: BodyMeasurements,
                body_vertices: np.ndarray, body_faces: np.ndarray) -> ProgramResult:
    """Style (dict of the category's parameters) -> garment vertices on the given rest body."""
    spec = category_spec(category)
    dims = spec.layout
    if dims.kind == "tube":
        pos, fixed = _tube_targets(topo, dims, m, style)
    elif dims.kind == "trousers":
        pos, fixed = _trousers_targets(topo, dims, m, style)
    else:
        pos, fixed = _tee_targets(topo, dims, m, style, spec.tee)
    pos = biharmonic_fill(topo.faces, pos, fixed)
    # The front edges of an opening are not smoothed (pushed out only): the uniform Laplacian would
    # pull each edge into its own panel and open a gap where the fronts should meet.
    on_cut = np.flatnonzero(topo.cut_side) if topo.cut_side is not None and topo.cut_side.any() else None
    pos = enforce_clearance(pos, topo.faces, body_vertices, body_faces, CLEARANCE_M, pinned=on_cut)
    if on_cut is not None and style.get("lapel_width", 0.0) > 0:
        from garverse.geometry.collision import push_out_of_body
        from garverse.geometry.normals import vertex_normals

        pos = _fold_lapels(pos, topo, dims, m, style, vertex_normals(pos, topo.faces))
        collar = topo.vertex_lattice[:, 1] > dims.torso_rows + dims.yoke_rows
        z_nb = m.z_neck_base - 0.01
        pos[collar] = _collar(pos, topo, dims, m, style, float(m.section(np.array([z_nb]))[0, 1]))[collar]
        pos = push_out_of_body(pos, body_vertices, body_faces, CLEARANCE_M, max_rounds=1, clearance=CLEARANCE_M)
    if on_cut is not None:
        # Overlapping (or edge-to-edge) fronts: the left front lies over the right one.
        lat = topo.vertex_lattice
        left, right = _front_halves(topo, lat[:, 0], lat[:, 2].astype(float), dims.sleeve_cols + dims.torso_cols / 2)
        inner = np.flatnonzero(right)
        away = pos[inner] - np.concatenate([m.section(pos[inner, 2])[:, :2], pos[inner, 2:]], axis=1)
        pos = separate_layers(pos, topo.faces, np.flatnonzero(left), inner, away)
    return ProgramResult(pos, ~fixed)
