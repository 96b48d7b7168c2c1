"""Pose sampler: limits, determinism, per-kind geometry, no gross self-penetration, files."""

import json

import numpy as np
import pytest
import roma
import torch

from garverse.body.poses import (
    POSE_KINDS, JointLimits, PoseFileError, clamp_to_limits, load_poses, sample_pose, sample_poses,
    save_poses,
)
from garverse.body.poses import rest_offsets_deg

SAMPLES_PER_KIND = 12


def _forward(body, poses):
    params = body.default_params(len(poses))
    params.pose_rotvec = torch.from_numpy(np.asarray(poses, np.float32))
    with torch.no_grad():
        return body.forward(params)


@pytest.fixture(scope="module")
def sampled(body):
    """{kind: ((n, J, 3) poses, (n, J, 3) posed joints, (n, J, 4, 4) bone transforms)}."""
    rng = np.random.default_rng(7)
    out = {}
    for kind in POSE_KINDS:
        poses = np.stack([sample_pose(rng, body, kind) for _ in range(SAMPLES_PER_KIND)])
        st = _forward(body, poses)
        out[kind] = (poses, st.joints_posed.numpy(), st.bone_transforms.numpy())
    return out


def test_local_axes_are_world_aligned(body):
    """The documented premise of the joint frames: local-ref axis k rotates about world axis k."""
    bones = ["upperleg01.L", "lowerleg01.R", "spine03", "head", "upperarm01.L", "lowerarm01.R", "foot.L"]
    params = body.default_params(3 * len(bones))
    for n, bone in enumerate(bones):
        for k in range(3):
            params.pose_rotvec[3 * n + k, body.bone_index(bone), k] = 0.3
    with torch.no_grad():
        tr = body.forward(params).bone_transforms
    for n, bone in enumerate(bones):
        for k in range(3):
            w = roma.rotmat_to_rotvec(tr[3 * n + k, body.bone_index(bone), :3, :3]) / 0.3
            assert torch.allclose(w, torch.eye(3)[k], atol=0.1), (bone, k, w)


def test_anatomical_signs(body):
    """Hip / knee / shoulder flexion and abduction move the child joint the anatomical way."""
    lim = JointLimits.for_body(body)
    sk = _forward(body, np.zeros((1, body.num_bones, 3))).joints_posed[0].numpy()

    def moved(bone, axis, child, deg=30.0):
        a = np.zeros((body.num_bones, 3))
        a[body.bone_index(bone), axis] = np.deg2rad(deg)
        j = _forward(body, lim.from_anatomical(a)[None]).joints_posed[0].numpy()
        return j[body.bone_index(child)] - sk[body.bone_index(child)]

    assert moved("upperleg01.L", 0, "lowerleg01.L")[1] < -0.1      # hip flexion: knee forward (-y)
    assert moved("upperleg01.R", 1, "lowerleg01.R")[0] < -0.1      # right abduction: knee to -x
    assert moved("lowerleg01.L", 0, "foot.L")[1] > 0.1             # knee flexion: ankle backwards
    assert moved("upperarm01.L", 1, "lowerarm01.L")[2] > 0.05      # shoulder abduction: elbow up
    assert moved("upperarm01.R", 0, "lowerarm01.R")[1] < -0.05     # shoulder flexion: forward
    assert moved("spine01", 0, "head", 20)[1] < -0.02              # spine flexion: head forward
    assert moved("spine03", 2, "lowerarm01.L", 20)[1] > 0.02       # twist to the left: L elbow back


def test_limits_respected_and_rest_inside(body, sampled):
    lim = JointLimits.for_body(body)
    assert lim.contains(np.zeros((body.num_bones, 3)))
    for kind, (poses, _, _) in sampled.items():
        assert poses.dtype == np.float32 and poses.shape == (SAMPLES_PER_KIND, body.num_bones, 3)
        assert lim.contains(poses).all(), kind


def test_clamp_to_limits(body):
    lim = JointLimits.for_body(body)
    rng = np.random.default_rng(0)
    wild = rng.normal(0, 1.5, (5, body.num_bones, 3))
    wild[:, 0] = 0.0
    c = clamp_to_limits(wild, body)
    assert lim.contains(c).all()
    assert not lim.contains(wild).any()
    np.testing.assert_allclose(clamp_to_limits(c, body), c, atol=1e-6)  # idempotent
    inside = sample_pose(rng, body, "walking")
    np.testing.assert_allclose(clamp_to_limits(inside, body), inside, atol=1e-6)
    # the knee cannot hyperextend more than 5 degrees
    a = np.zeros((body.num_bones, 3))
    a[body.bone_index("lowerleg01.L"), 0] = -1.0
    back = lim.to_anatomical(clamp_to_limits(lim.from_anatomical(a), body))
    rest_knee_deg = rest_offsets_deg(body)["lowerleg01.L"][0]
    assert 5.0 < rest_knee_deg < 15.0  # anny's rest knee is slightly bent
    assert back[body.bone_index("lowerleg01.L"), 0] == pytest.approx(-np.deg2rad(5 + rest_knee_deg), abs=1e-6)


def test_determinism_under_seed(body):
    a, ka = sample_poses(np.random.default_rng(3), body, 6)
    b, kb = sample_poses(np.random.default_rng(3), body, 6)
    c, _ = sample_poses(np.random.default_rng(4), body, 6)
    assert ka == kb and np.array_equal(a, b)
    assert not np.allclose(a, c)
    assert set(kb) <= set(POSE_KINDS)
    only, kinds = sample_poses(np.random.default_rng(3), body, 4, kinds=["sitting"])
    assert kinds == ["sitting"] * 4
    with pytest.raises(ValueError, match="unknown pose kind"):
        sample_poses(np.random.default_rng(3), body, 2, kinds=["dancing"])


def _angle_deg(u, v):
    u = u / np.linalg.norm(u, axis=-1, keepdims=True)
    v = v / np.linalg.norm(v, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip((u * v).sum(-1), -1, 1)))


def test_walking_has_one_hip_flexed_and_one_extended(body, sampled):
    _, j, _ = sampled["walking"]
    hip_l, hip_r = body.bone_index("upperleg01.L"), body.bone_index("upperleg01.R")
    knee_l, knee_r = body.bone_index("lowerleg01.L"), body.bone_index("lowerleg01.R")
    # sagittal thigh angle, forward = flexed thigh, backward = extended
    sag_l = np.degrees(np.arctan2(j[:, hip_l, 1] - j[:, knee_l, 1], j[:, hip_l, 2] - j[:, knee_l, 2]))
    sag_r = np.degrees(np.arctan2(j[:, hip_r, 1] - j[:, knee_r, 1], j[:, hip_r, 2] - j[:, knee_r, 2]))
    lead, trail = np.maximum(sag_l, sag_r), np.minimum(sag_l, sag_r)
    assert (lead > 8.0).all() and (trail < 0.0).all(), (lead, trail)


def test_sitting_hips_and_knees_flexed(body, sampled):
    _, j, _ = sampled["sitting"]
    for s in ("L", "R"):
        hip, knee, ankle = (body.bone_index(f"{b}.{s}") for b in ("upperleg01", "lowerleg01", "foot"))
        thigh = j[:, knee] - j[:, hip]
        shin = j[:, ankle] - j[:, knee]
        hip_flex = _angle_deg(thigh, np.array([0.0, 0.0, -1.0]))
        knee_flex = _angle_deg(thigh, shin)
        assert (hip_flex > 45).all() and (hip_flex < 105).all()
        assert (knee_flex > 45).all() and (knee_flex < 105).all()


def test_arm_kinds(body, sampled):
    wl, wr = body.bone_index("wrist.L"), body.bone_index("wrist.R")
    head = body.bone_index("head")
    _, j, _ = sampled["arms_raised"]
    assert (np.maximum(j[:, wl, 2], j[:, wr, 2]) > j[:, head, 2]).all()
    _, j, _ = sampled["t_pose"]
    sh = body.bone_index("upperarm01.L")
    assert (np.abs(j[:, wl, 2] - j[:, sh, 2]) < 0.12).all() and (j[:, wl, 0] > 0.6).all()
    _, j, _ = sampled["arms_crossed"]
    assert (j[:, wl, 0] < 0.05).all() and (j[:, wr, 0] > -0.05).all()  # wrists across the midline
    # in front of the chest (its front is at y ~ -0.14 m; wrist radius ~2.5 cm)
    assert (j[:, wl, 1] < -0.165).all() and (j[:, wr, 1] < -0.165).all()
    _, j, _ = sampled["hands_on_hips"]
    for w, x in ((wl, 0.19), (wr, -0.19)):
        np.testing.assert_allclose(j[:, w], np.broadcast_to([x, -0.02, 0.13], j[:, w].shape), atol=0.06)


def _segment_distance(p0, p1, q0, q1, n=16):
    t = np.linspace(0, 1, n)
    a = p0[..., None, :] + t[:, None] * (p1 - p0)[..., None, :]
    b = q0[..., None, :] + t[:, None] * (q1 - q0)[..., None, :]
    return np.linalg.norm(a[..., :, None, :] - b[..., None, :, :], axis=-1).min(axis=(-1, -2))


def test_no_gross_self_penetration(body, sampled):
    """Legs never cross through each other; elbows and wrists stay out of the torso."""
    idx = {n: body.bone_index(n) for n in body.bone_labels}
    rest = _forward(body, np.zeros((1, body.num_bones, 3)))
    v_rest = rest.vertices_rest[0].numpy()
    w = body.skin_weights.numpy()
    torso_bones = [idx[b] for b in ("spine05", "spine04", "spine03", "spine02")]
    is_torso = w[:, torso_bones].sum(1) > 0.5
    for kind, (_, j, tr) in sampled.items():
        for a, b in (("upperleg02", "lowerleg01"), ("lowerleg01", "foot")):
            d = _segment_distance(j[:, idx[f"{a}.L"]], j[:, idx[f"{b}.L"]],
                                  j[:, idx[f"{a}.R"]], j[:, idx[f"{b}.R"]])
            assert (d > 0.09).all(), (kind, a, d.min())  # thigh / shin diameter ~0.1 m
        assert (j[:, idx["foot.L"], 0] > j[:, idx["foot.R"], 0]).all(), kind
        # arm joints mapped back into the spine03 frame (rest coordinates) must lie outside the
        # torso's cross-section there (an ellipse fitted to its rest extent at the joint's height,
    # shrunk by 1 cm)
        inv = np.linalg.inv(tr[:, idx["spine03"]])
        for name in ("lowerarm01.L", "lowerarm01.R", "wrist.L", "wrist.R"):
            p = np.einsum("nab,nb->na", inv[:, :3, :3], j[:, idx[name]]) + inv[:, :3, 3]
            for pt in p:
                band = is_torso & (np.abs(v_rest[:, 2] - pt[2]) < 0.02)
                if band.sum() < 20:
                    continue
                lo, hi = v_rest[band, :2].min(0), v_rest[band, :2].max(0)
                centre, half = (lo + hi) / 2, (hi - lo) / 2 - 0.01  # elliptical section
                inside = (((pt[:2] - centre) / half) ** 2).sum() < 1.0
                assert not inside, (kind, name, pt)


def test_save_load_round_trip(body, tmp_path):
    poses, _ = sample_poses(np.random.default_rng(1), body, 3)
    for name in ("p.npz", "p.json"):
        save_poses(tmp_path / name, poses, body)
        np.testing.assert_allclose(load_poses(tmp_path / name, body), poses, atol=1e-7)
    # a bone -> rotvec mapping, subset of bones, any order
    (tmp_path / "named.json").write_text(json.dumps({"lowerleg01.L": [0.5, 0, 0], "spine01": [0, 0, 0.1]}))
    named = load_poses(tmp_path / "named.json", body)
    assert named.shape == (1, body.num_bones, 3)
    assert named[0, body.bone_index("lowerleg01.L"), 0] == pytest.approx(0.5)
    assert np.count_nonzero(named) == 2
    # (N, J, 3) with a permuted bone list
    perm = np.random.default_rng(0).permutation(body.num_bones)
    np.savez(tmp_path / "perm.npz", poses=poses[:, perm], bone_labels=np.array(body.bone_labels)[perm])
    np.testing.assert_allclose(load_poses(tmp_path / "perm.npz", body), poses)


@pytest.mark.parametrize("content, match", [
    ('{"upperleg01.X": [0, 0, 0]}', "unknown bone"),
    ('{"head": [0, 0]}', "3-vector"),
    ('{"bone_labels": ["head"], "poses": [[[0, 0, 0]], [[1, 1]]]}', "not a numeric|must be"),
    ('{"bone_labels": ["head", "neck01"], "poses": [[[0, 0, 0]]]}', "must be"),
    ('{"head": [NaN, 0, 0]}', "non-finite"),
    ("not json at all", "cannot read"),
    ("[1, 2, 3]", "expected"),
])
def test_bad_pose_files_rejected(body, tmp_path, content, match):
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(PoseFileError, match=match):
        load_poses(path, body)


def test_bad_pose_paths_rejected(body, tmp_path):
    with pytest.raises(PoseFileError, match="not found"):
        load_poses(tmp_path / "missing.npz", body)
    (tmp_path / "p.txt").write_text("x")
    with pytest.raises(PoseFileError, match="npz or .json"):
        load_poses(tmp_path / "p.txt", body)
    np.savez(tmp_path / "nolabels.npz", poses=np.zeros((1, body.num_bones, 3)))
    with pytest.raises(PoseFileError, match="bone_labels"):
        load_poses(tmp_path / "nolabels.npz", body)
    with pytest.raises(ValueError, match="must be"):
        save_poses(tmp_path / "x.npz", np.zeros((2, 5, 3)), body)
