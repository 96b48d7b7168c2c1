"""Skinned glTF 2.0 binary (.glb) meshes bound to the body's skeleton, so a garment (or the body)
re-poses in Blender or any glTF viewer.

trimesh's glTF exporter writes no skins, so this writer builds the file with pygltflib, which
handles the container (buffers, accessors, the GLB chunks) but leaves the skinning semantics to us:

- The mesh is stored in its **rest** pose (the bind pose) and the skeleton's joints in the **posed**
  pose, so the file shows the pose of the photo and rotating a joint re-poses the mesh.
- Joint ``j``'s node holds its local transform ``inv(P_parent) P_j``, with ``P_j = T_j R_j`` the
  posed global bone frame, ``T_j`` the rest -> posed skinning transform (what our LBS uses) and
  ``R_j`` the rest global bone frame; its inverse bind matrix is ``inv(R_j)``. A viewer then computes
  ``sum_j w_j P_j inv(R_j) x = sum_j w_j T_j x``: exactly our LBS (paper Eq. 6 / 10).
- glTF is Y-up with +Z towards the viewer; our world is anny's (Z-up, the subject faces -Y). The
  conversion ``C``: (x, y, z) -> (x, z, -y) is applied here, at the file boundary, to vertices and
  (by conjugation, ``C M C^-1``) to every bone frame; nothing else in the package sees it.
- Up to 8 influences per vertex (two JOINTS/WEIGHTS sets), the largest weights, renormalised.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np

from garverse.io.atomic import atomic_path

#: World (anny: Z-up, subject faces -Y) -> glTF (Y-up, front +Z) axis change.
WORLD_TO_GLTF = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
#: Influences kept per vertex (two sets of four).
MAX_INFLUENCES = 8


def _conj(m: np.ndarray) -> np.ndarray:
    """(..., 4, 4) world-frame transforms -> the same transforms in glTF coordinates (C M C^-1)."""
    c = np.eye(4)
    c[:3, :3] = WORLD_TO_GLTF
    return c @ m @ c.T


def top_influences(weights: np.ndarray, k: int = MAX_INFLUENCES) -> tuple[np.ndarray, np.ndarray]:
    """(V, J) dense skinning weights -> (V, k) joint indices and (V, k) weights summing to 1, the
    k largest per vertex (ties broken by joint index)."""
    w = np.asarray(weights, dtype=np.float64)
    k = min(k, w.shape[1])
    idx = np.argsort(-w, axis=1, kind="stable")[:, :k]
    top = np.take_along_axis(w, idx, axis=1)
    s = top.sum(1, keepdims=True)
    if np.any(s <= 0):
        raise ValueError("every vertex needs a positive skinning weight")
    return idx, top / s


def write_skinned_glb(path: str | os.PathLike, vertices_rest: np.ndarray, faces: np.ndarray,
                      skin_weights: np.ndarray, bone_labels: Sequence[str], bone_parents: Sequence[int],
                      rest_bone_frames: np.ndarray, bone_transforms: np.ndarray, name: str = "mesh",
                      colour_rgba: Sequence[float] = (0.6, 0.6, 0.6, 1.0)) -> Path:
    """Write one skinned mesh with its skeleton to ``path`` (atomically).

    Args:
        vertices_rest: (V, 3) float, the mesh in the rest pose, world metres.
        faces: (F, 3) int, counter-clockwise seen from outside.
        skin_weights: (V, J) dense weights, rows summing to 1 (J = len(bone_labels)).
        bone_labels: J joint names; bone_parents: J parent indices (-1 for the root), parents first.
        rest_bone_frames: (J, 4, 4) rest global bone frames R_j, world.
        bone_transforms: (J, 4, 4) rest -> posed skinning transforms T_j, world (``BodyState``).
        name: the mesh's name in the file; colour_rgba: its base colour (linear RGBA in [0, 1]).
    Returns:
        the written path.
    """
    import pygltflib as gl

    v = np.asarray(vertices_rest, np.float64)
    f = np.asarray(faces, np.int64)
    num_joints = len(bone_labels)
    rest = np.asarray(rest_bone_frames, np.float64)
    tr = np.asarray(bone_transforms, np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise ValueError("vertices must be (V, 3) and faces (F, 3), F > 0")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError("face indices out of range")
    if skin_weights.shape != (len(v), num_joints) or rest.shape != (num_joints, 4, 4) or tr.shape != rest.shape:
        raise ValueError("weights must be (V, J) and bone frames / transforms (J, 4, 4)")
    parents = [int(p) for p in bone_parents]
    if len(parents) != num_joints or parents[0] != -1 or any(not 0 <= p < j for j, p in enumerate(parents) if j):
        raise ValueError("bone_parents must list parents before children, with the root (-1) first")

    posed = _conj(tr @ rest)
    ibm = np.linalg.inv(_conj(rest))
    local = posed.copy()
    for j, p in enumerate(parents):
        if p >= 0:
            local[j] = np.linalg.inv(posed[p]) @ posed[j]
    positions = (v @ WORLD_TO_GLTF.T).astype(np.float32)
    joints, weights = top_influences(skin_weights)
    pad = MAX_INFLUENCES - joints.shape[1]
    if pad > 0:
        joints = np.pad(joints, ((0, 0), (0, pad)))
        weights = np.pad(weights, ((0, 0), (0, pad)))
    joints[weights == 0] = 0  # glTF: unused influences name joint 0 (validator ACCESSOR_JOINTS_USED_ZERO_WEIGHT)
    joints = joints.astype(np.uint16)
    weights = weights.astype(np.float32)
    indices = f.astype(np.uint32).ravel()

    blobs: list[bytes] = []
    views: list[gl.BufferView] = []
    accessors: list[gl.Accessor] = []

    def add(array: np.ndarray, component: int, kind: str, target: int | None, minmax: bool = False) -> int:
        offset = sum(len(b) for b in blobs)
        data = np.ascontiguousarray(array).tobytes()
        blobs.append(data + b"\0" * (-len(data) % 4))
        views.append(gl.BufferView(buffer=0, byteOffset=offset, byteLength=len(data), target=target))
        count = len(array) if kind != "SCALAR" else array.size
        acc = gl.Accessor(bufferView=len(views) - 1, componentType=component, count=int(count), type=kind)
        if minmax:
            acc.min = array.min(0).astype(float).tolist()
            acc.max = array.max(0).astype(float).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    a_pos = add(positions, gl.FLOAT, gl.VEC3, gl.ARRAY_BUFFER, minmax=True)
    a_idx = add(indices, gl.UNSIGNED_INT, gl.SCALAR, gl.ELEMENT_ARRAY_BUFFER)
    a_j0 = add(joints[:, :4], gl.UNSIGNED_SHORT, gl.VEC4, gl.ARRAY_BUFFER)
    a_w0 = add(weights[:, :4], gl.FLOAT, gl.VEC4, gl.ARRAY_BUFFER)
    a_j1 = add(joints[:, 4:8], gl.UNSIGNED_SHORT, gl.VEC4, gl.ARRAY_BUFFER)
    a_w1 = add(weights[:, 4:8], gl.FLOAT, gl.VEC4, gl.ARRAY_BUFFER)
    # glTF matrices are column-major: a row-major numpy matrix's transpose, flattened.
    a_ibm = add(np.stack([m.T for m in ibm]).astype(np.float32).reshape(num_joints, 16), gl.FLOAT, gl.MAT4, None)

    joint_nodes = [gl.Node(name=str(bone_labels[j]), matrix=local[j].T.ravel().tolist(),
                           children=[c for c, p in enumerate(parents) if p == j]) for j in range(num_joints)]
    mesh_node = gl.Node(name=name, mesh=0, skin=0)
    nodes = joint_nodes + [mesh_node]
    attributes = gl.Attributes(POSITION=a_pos, JOINTS_0=a_j0, WEIGHTS_0=a_w0, JOINTS_1=a_j1, WEIGHTS_1=a_w1)
    material = gl.Material(name=f"{name}_material", doubleSided=True,
                           pbrMetallicRoughness=gl.PbrMetallicRoughness(baseColorFactor=[float(c) for c in colour_rgba],
                                                                        metallicFactor=0.0, roughnessFactor=0.9))
    blob = b"".join(blobs)
    doc = gl.GLTF2(
        asset=gl.Asset(generator="garverse", version="2.0"),
        scene=0,
        scenes=[gl.Scene(nodes=[0, num_joints])],
        nodes=nodes,
        meshes=[gl.Mesh(name=name, primitives=[gl.Primitive(attributes=attributes, indices=a_idx, material=0)])],
        materials=[material],
        skins=[gl.Skin(name=f"{name}_skeleton", joints=list(range(num_joints)), skeleton=0, inverseBindMatrices=a_ibm)],
        accessors=accessors,
        bufferViews=views,
        buffers=[gl.Buffer(byteLength=len(blob))],
    )
    doc.set_binary_blob(blob)
    out = Path(path)
    with atomic_path(out) as tmp:
        doc.save_binary(str(tmp))
    return out


def read_skinned_glb(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read back what :func:`write_skinned_glb` wrote, in world coordinates: ``vertices_rest`` (V, 3),
    ``faces`` (F, 3), ``joints`` / ``weights`` (V, 8), ``joint_globals`` (J, 4, 4) posed global joint
    frames (from the node hierarchy), ``inverse_bind`` (J, 4, 4), and ``vertices_skinned`` (V, 3) =
    what a glTF viewer shows (sum_j w_j G_j IBM_j x)."""
    import pygltflib as gl

    doc = gl.GLTF2().load_binary(str(path))
    blob = doc.binary_blob()

    def arr(i: int) -> np.ndarray:
        acc = doc.accessors[i]
        view = doc.bufferViews[acc.bufferView]
        dtype = {gl.FLOAT: np.float32, gl.UNSIGNED_INT: np.uint32, gl.UNSIGNED_SHORT: np.uint16}[acc.componentType]
        width = {gl.SCALAR: 1, gl.VEC3: 3, gl.VEC4: 4, gl.MAT4: 16}[acc.type]
        data = np.frombuffer(blob, dtype, acc.count * width, view.byteOffset + (acc.byteOffset or 0))
        return data.reshape(acc.count, width) if width > 1 else data

    prim = doc.meshes[0].primitives[0]
    at = prim.attributes
    cinv = WORLD_TO_GLTF.T
    skin = doc.skins[0]
    num_joints = len(skin.joints)
    local = np.stack([np.asarray(doc.nodes[j].matrix, np.float64).reshape(4, 4).T for j in skin.joints])
    parent = {c: p for p, n in enumerate(doc.nodes) for c in (n.children or [])}
    glob = np.zeros_like(local)
    for j in range(num_joints):  # parents come first
        glob[j] = local[j] if j not in parent else glob[parent[j]] @ local[j]
    ibm = np.stack([m.reshape(4, 4).T for m in arr(skin.inverseBindMatrices).astype(np.float64)])
    pos = arr(at.POSITION).astype(np.float64)
    joints = np.concatenate([arr(at.JOINTS_0), arr(at.JOINTS_1)], 1).astype(np.int64)
    weights = np.concatenate([arr(at.WEIGHTS_0), arr(at.WEIGHTS_1)], 1).astype(np.float64)
    mats = glob @ ibm
    ph = np.concatenate([pos, np.ones((len(pos), 1))], 1)
    skinned = np.einsum("vk,vkij,vj->vi", weights, mats[joints], ph)[:, :3]
    c = np.eye(4)
    c[:3, :3] = cinv
    return {"vertices_rest": pos @ cinv.T, "faces": arr(prim.indices).reshape(-1, 3).astype(np.int64),
            "joints": joints, "weights": weights, "joint_globals": c @ glob @ c.T,
            "inverse_bind": ibm, "vertices_skinned": skinned @ cinv.T}
