import hashlib
import os
import shutil
import struct
import sys

import mujoco
import numpy as np
import pytest
import torch

from torchrl_mmppo.envs.motions import (
    AMP_FEATURE_DIM,
    FIELD_DIMS,
    KNOWN_FILES,
    MotionLibrary,
    amp_features,
    assets_dir,
    quat_to_matrix,
    read_epmocap,
)
from torchrl_mmppo.envs.walker import set_pose

MOCAP_2020 = os.path.join(assets_dir(), "mocap_2020.bin")


def write_epmocap(path, clips):
    """Write an EPMOCAP1 file: clips = [(name, dt, {field: float32 [T, d]})]."""
    out = [b"EPMOCAP1", struct.pack("<I", len(clips))]
    for name, dt, fields in clips:
        n = name.encode()
        T = next(iter(fields.values())).shape[0]
        out += [struct.pack("<I", len(n)), n, struct.pack("<Id", T, dt), struct.pack("<I", len(fields))]
        for fname, value in fields.items():
            f = fname.encode()
            out += [struct.pack("<I", len(f)), f, struct.pack("<I", value.shape[1]), value.astype("<f4").tobytes()]
    with open(path, "wb") as fh:
        fh.write(b"".join(out))


def synthetic_fields(T, rng, **override):
    """Random fields within the plausible ranges checked on load: small values, unit quaternions, root 1 m up."""
    fields = {k: (0.1 * rng.normal(size=(T, d))).astype(np.float32) for k, d in FIELD_DIMS.items()}
    for k in ("quaternion", "body_quaternions"):
        q = fields[k].reshape(T, -1, 4) + np.array([1, 0, 0, 0], np.float32)
        fields[k] = (q / np.linalg.norm(q, axis=-1, keepdims=True)).reshape(T, -1).astype(np.float32)
    fields["position"][:, 2] += 1.0
    fields["center_of_mass"] = fields["position"] + 0.1 * fields["center_of_mass"]
    fields.update(override)
    return fields


# ---- files and selection


def test_known_files_sha_and_counts():
    for fname, known in KNOWN_FILES.items():
        with open(os.path.join(assets_dir(), fname), "rb") as f:
            assert hashlib.sha256(f.read()).hexdigest() == known.sha256
    assert MotionLibrary(walker_version="2019").clip_ids == ["CMU_077_02"]
    assert MotionLibrary(walker_version=None).num_clips == 36 + 1


def test_default_library(library):
    assert library.num_clips == 36 and len(set(library.clip_ids)) == 36
    assert library.dt == pytest.approx(0.03)
    assert all(v == "2020" for v in library.walker_versions)
    assert library.total_frames == int(library.lengths.sum()) == library.fields["joints"].shape[0]
    for name, d in FIELD_DIMS.items():
        assert library.fields[name].shape == (library.total_frames, d) and library.fields[name].dtype == torch.float32
    assert library.lengths.min() > 10
    assert library.starts[1] == library.lengths[0]


def test_select_clips_and_unknown_id(library):
    lib = MotionLibrary(clips=["CMU_016_25", "CMU_016_22"])
    assert lib.clip_ids == ["CMU_016_25", "CMU_016_22"]
    k = library.clip_index("CMU_016_25")
    s, n = int(library.starts[k]), int(library.lengths[k])
    assert torch.equal(lib.fields["joints"][:n], library.fields["joints"][s:s + n])
    with pytest.raises(KeyError, match="CMU_016_22"):
        MotionLibrary(clips=["CMU_999_99"])
    with pytest.raises(ValueError, match="2019"):
        MotionLibrary(clips=["CMU_077_02"])
    with pytest.raises(KeyError, match="available"):
        library.clip_index("nope")


def test_package_missing_message(monkeypatch):
    monkeypatch.setitem(sys.modules, "envpool_assets", None)
    with pytest.raises(ImportError, match="pip install envpool-assets==0.4.1"):
        MotionLibrary()


def test_truncated_file_names_clip_field_and_offset(tmp_path):
    path = tmp_path / "mocap_2020.bin"
    with open(MOCAP_2020, "rb") as f:
        data = f.read()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"truncated .*clip \d+ \('CMU_\d+_\d+'\).*byte offset \d+"):
        MotionLibrary.from_file(path)
    path.write_bytes(data + b"\0")
    with pytest.raises(ValueError, match="trailing"):
        MotionLibrary.from_file(path)


def test_corrupt_files(tmp_path):
    path = tmp_path / "copy.bin"
    shutil.copy(MOCAP_2020, path)
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="sha256"):
        MotionLibrary.from_file(path, sha256=KNOWN_FILES["mocap_2020.bin"].sha256)
    path.write_bytes(b"EPMOCAP2" + bytes(raw[8:]))
    with pytest.raises(ValueError, match="magic"):
        read_epmocap(path)
    rng = np.random.default_rng(0)
    write_epmocap(tmp_path / "dim.bin", [("a", 0.03, synthetic_fields(4, rng, joints=np.zeros((4, 55), np.float32)))])
    with pytest.raises(ValueError, match="'joints' of clip 0 \\('a'\\) has dim 55, expected 56"):
        read_epmocap(tmp_path / "dim.bin")
    fields = synthetic_fields(4, rng)
    del fields["appendages"]
    write_epmocap(tmp_path / "missing.bin", [("a", 0.03, fields)])
    with pytest.raises(ValueError, match="lacks fields \\['appendages'\\]"):
        read_epmocap(tmp_path / "missing.bin")


@pytest.fixture(scope="module")
def real_clip():
    """The first bundled clip's fields, as written in the file."""
    return read_epmocap(MOCAP_2020)[0]


@pytest.mark.parametrize("field, frame, column, change, message", [
    ("joints", 17, 5, 8.0, r"beyond the plausible 3.14259 rad"),
    ("joints_velocity", 3, 0, 500.0, "beyond the plausible 100 rad/s"),
    ("velocity", 9, 1, 80.0, r"beyond the plausible 20 m/s"),
    ("appendages", 4, 3, 10.0, "beyond the plausible 3 m from the root"),
    ("position", 2, 2, -5.0, r"a root height outside \[-0.5, 5.0\] m"),
    ("quaternion", 6, 0, 0.5, "the norm of a quaternion"),
    ("body_quaternions", 8, 12, 0.5, "the norm of a quaternion"),
])
def test_implausible_values_name_clip_field_and_frame(tmp_path, real_clip, field, frame, column, change, message):
    """Before: a file whose bytes changed (e.g. a joint 8 rad off) but that has no checksum was accepted."""
    fields = {k: v.copy() for k, v in real_clip.fields.items()}
    fields[field][frame, column] += change
    write_epmocap(tmp_path / "bad.bin", [(real_clip.name, real_clip.dt, fields)])
    col = column if field not in ("velocity", "appendages", "quaternion", "body_quaternions") else \
        column - column % (4 if "quaternion" in field else 3)
    pattern = (rf"field '{field}' of clip 0 \('{real_clip.name}'\), frame {frame}, column {col}: .* is {message}")
    with pytest.raises(ValueError, match=pattern):
        MotionLibrary.from_file(tmp_path / "bad.bin")


@pytest.mark.parametrize("field, frame, column, value, message", [
    ("position", 5, 0, 1e30, r"beyond the plausible 100 m \(world bound"),
    ("position", 5, 1, -250.0, r"beyond the plausible 100 m \(world bound"),
    ("center_of_mass", 5, 2, 1e30, "beyond the plausible 1 m from the root"),
    ("center_of_mass", 0, 0, 1e30, r"beyond the plausible 100 m from the origin"),
    ("body_positions", 5, 40, 1e30, "beyond the plausible 3 m from the root"),
    ("body_positions", 7, 3, 4.0, "beyond the plausible 3 m from the root"),
])
def test_implausible_positions_com_and_bodies_are_refused(tmp_path, real_clip, field, frame, column, value, message):
    """Issue 33, case 5. Before: 1e30 in position x/y, center_of_mass or body_positions was accepted (rewards of -9e27)."""
    fields = {k: v.copy() for k, v in real_clip.fields.items()}
    fields[field][frame, column] = value if abs(value) > 100 else fields["position"][frame, column % 3] + value
    write_epmocap(tmp_path / "bad.bin", [(real_clip.name, real_clip.dt, fields)])
    pattern = rf"field '{field}' of clip 0 \('{real_clip.name}'\), frame {frame}, column {column - column % 3}: .* is {message}"
    with pytest.raises(ValueError, match=pattern):
        MotionLibrary.from_file(tmp_path / "bad.bin")


def test_every_bundled_clip_passes_the_range_checks():
    """The bounds leave the shipped data inside (both files), so they can only refuse damaged input."""
    for fname in KNOWN_FILES:
        assert read_epmocap(os.path.join(assets_dir(), fname))


def test_joint_range_is_checked_when_given(tmp_path, real_clip, walker):
    write_epmocap(tmp_path / "ok.bin", [(real_clip.name, real_clip.dt, real_clip.fields)])
    assert MotionLibrary.from_file(tmp_path / "ok.bin", joint_range=walker.joint_range).num_clips == 1
    fields = {k: v.copy() for k, v in real_clip.fields.items()}
    c = int(np.argmin(walker.joint_range[:, 1]))  # the joint with the tightest upper limit
    assert walker.joint_range[c, 1] + 0.2 < np.pi
    fields["joints"][5, c] = walker.joint_range[c, 1] + 0.2  # within +-pi, outside the joint's own range
    write_epmocap(tmp_path / "bad.bin", [(real_clip.name, real_clip.dt, fields)])
    MotionLibrary.from_file(tmp_path / "bad.bin")  # no range given: only the +-pi bound applies
    with pytest.raises(ValueError, match=rf"'joints' of clip 0 .*, frame 5, column {c}: .* is outside the joint's range"):
        MotionLibrary.from_file(tmp_path / "bad.bin", joint_range=walker.joint_range)


def test_non_finite_value_names_the_frame(tmp_path, real_clip):
    fields = {k: v.copy() for k, v in real_clip.fields.items()}
    fields["end_effectors"][7, 2] = np.nan
    write_epmocap(tmp_path / "nan.bin", [(real_clip.name, real_clip.dt, fields)])
    with pytest.raises(ValueError, match="'end_effectors' of clip 0 .* non-finite values \\(first at frame 7, column 2\\)"):
        read_epmocap(tmp_path / "nan.bin")


# ---- lookup, interpolation, sampling on a small synthetic file with hand-computable values


@pytest.fixture
def tiny(tmp_path):
    rng = np.random.default_rng(1)
    half = np.sqrt(0.5)
    quat = np.array([[1, 0, 0, 0], [half, 0, 0, half], [0, 0, 0, 1]], np.float32)  # 0, 90, 180 deg about z
    a = synthetic_fields(3, rng, quaternion=quat, joints=np.arange(3 * 56, dtype=np.float32).reshape(3, 56) / 100)
    b = synthetic_fields(5, rng)
    write_epmocap(tmp_path / "tiny.bin", [("a", 0.1, a), ("b", 0.1, b)])
    return MotionLibrary.from_file(tmp_path / "tiny.bin"), a, b


def test_frame_integer_and_fractional(tiny):
    lib, a, b = tiny
    f = lib.frame(torch.tensor([0, 1]), torch.tensor([2, 4]))
    assert torch.equal(f["joints"], torch.tensor(np.stack([a["joints"][2], b["joints"][4]])))
    f = lib.frame(torch.tensor([0]), torch.tensor([0.25]))
    np.testing.assert_allclose(f["joints"][0].numpy(), 0.75 * a["joints"][0] + 0.25 * a["joints"][1], rtol=1e-6)
    # nlerp halfway between 0 and 90 deg about z is 45 deg about z
    q = lib.frame(torch.tensor([0]), torch.tensor([0.5]))["quaternion"][0].numpy()
    np.testing.assert_allclose(q, [np.cos(np.pi / 8), 0, 0, np.sin(np.pi / 8)], atol=1e-6)
    bq = lib.frame(torch.tensor([1]), torch.tensor([1.3]))["body_quaternions"].reshape(31, 4)
    np.testing.assert_allclose(bq.norm(dim=-1).numpy(), 1.0, atol=1e-6)
    # clamped into the clip; fractional past the end is the last frame
    last = lib.frame(torch.tensor([0, 0]), torch.tensor([7.5, -1.0]))["joints"]
    assert torch.equal(last[0], torch.tensor(a["joints"][2])) and torch.equal(last[1], torch.tensor(a["joints"][0]))
    with pytest.raises(IndexError):
        lib.frame(torch.tensor([2]), torch.tensor([0]))


def test_future(tiny):
    lib, a, b = tiny
    fut = lib.future(torch.tensor([1, 0]), torch.tensor([1, 1]), 3)
    assert fut["joints"].shape == (2, 3, 56)
    np.testing.assert_array_equal(fut["joints"][0].numpy(), b["joints"][[2, 3, 4]])
    np.testing.assert_array_equal(fut["joints"][1].numpy(), a["joints"][[2, 2, 2]])  # repeats the last frame
    assert lib.frames_left(torch.tensor([1, 0]), torch.tensor([1, 1])).tolist() == [3, 1]
    fut = lib.future(torch.tensor([1]), torch.tensor([0]), [0, 2])
    np.testing.assert_array_equal(fut["velocity"][0].numpy(), b["velocity"][[0, 2]])


def test_sample_uniform_over_valid_frames(tiny):
    lib = tiny[0]
    g = torch.Generator().manual_seed(0)
    clip, t = lib.sample(16000, generator=g, horizon=1)
    assert clip.dtype == t.dtype == torch.long
    pairs = (clip * 10 + t).tolist()
    valid = [0, 1, 10, 11, 12, 13]  # clip a: t in {0, 1}; clip b: t in {0..3}
    counts = np.array([pairs.count(v) for v in valid])
    assert counts.sum() == 16000
    expected = 16000 / 6
    assert np.all(np.abs(counts - expected) < 5 * np.sqrt(expected))
    c2, t2 = lib.sample(16000, generator=torch.Generator().manual_seed(0), horizon=1)
    assert torch.equal(clip, c2) and torch.equal(t, t2)
    with pytest.raises(ValueError, match="no clip"):
        lib.sample(1, horizon=5)


# ---- frames of the mocap fields, checked by forward kinematics on the real clips


def _fk(walker, data, f, t):
    set_pose(walker, data, f["position"][t], f["quaternion"][t], f["joints"][t])
    return data.xpos[walker.root_body_id].copy(), data.xmat[walker.root_body_id].reshape(3, 3).copy()


def test_fk_reproduces_stored_bodies(walker, library):
    data = mujoco.MjData(walker.model)
    face = walker.tracking_body_names.index("face")
    worst, worst_face = 0.0, 0.0
    for c in range(library.num_clips):
        s, n = int(library.starts[c]), int(library.lengths[c])
        f = {k: v[s:s + n].double().numpy() for k, v in library.fields.items()}
        for t in range(0, n, 7):
            root, rot = _fk(walker, data, f, t)
            err = np.abs(data.xpos[walker.tracking_body_ids] - f["body_positions"][t].reshape(31, 3)).max(-1)
            worst_face = max(worst_face, err[face])
            worst = max(worst, np.delete(err, face).max())
            q = f["body_quaternions"][t].reshape(31, 4)
            dots = np.abs((data.xquat[walker.tracking_body_ids] * q).sum(-1))
            assert dots.min() > 1 - 1e-6
            ego = (data.xpos[walker.appendage_body_ids] - root) @ rot  # R^T (p - p_root)
            np.testing.assert_allclose(ego.ravel(), f["appendages"][t], atol=1e-4)
            np.testing.assert_allclose(ego[:4].ravel(), f["end_effectors"][t], atol=1e-4)
    assert worst < 1e-4, f"FK misses stored body positions by {worst * 1000:.3f} mm"
    assert worst_face < 3e-3


def test_velocities_are_forward_differences(walker, library):
    """velocity: world frame; angular_velocity: root frame (free-joint qvel); all (x[t+1] - x[t]) / dt."""
    for c in (0, 17, 35):
        s, n = int(library.starts[c]), int(library.lengths[c])
        f = {k: v[s:s + n].double().numpy() for k, v in library.fields.items()}
        dt = library.dt
        np.testing.assert_allclose(f["velocity"][:-1], np.diff(f["position"], axis=0) / dt, atol=1e-4)
        np.testing.assert_allclose(f["joints_velocity"][:-1], np.diff(f["joints"], axis=0) / dt, atol=1e-3)
        for t in range(n - 1):
            d = np.zeros(3)
            mujoco.mju_subQuat(d, f["quaternion"][t + 1], f["quaternion"][t])  # body-frame rotation vector
            np.testing.assert_allclose(f["angular_velocity"][t], d / dt, atol=1e-3)


def test_center_of_mass_is_previous_frame(walker, library):
    """The stored CoM lags one frame behind the pose (documented dm_control data quirk)."""
    data = mujoco.MjData(walker.model)
    s, n = int(library.starts[0]), int(library.lengths[0])
    f = {k: v[s:s + n].double().numpy() for k, v in library.fields.items()}
    com = []
    for t in range(n):
        _fk(walker, data, f, t)
        mujoco.mj_comPos(walker.model, data)
        com.append(data.subtree_com[walker.root_body_id].copy())
    com = np.array(com)
    lag = f["center_of_mass"][1:] - com[:-1]
    assert np.abs(lag[:, :2]).max() < 3e-3 and np.all((lag[:, 2] < -0.01) & (lag[:, 2] > -0.025))


def test_2019_clip_is_fitted_to_the_2019_walker(walker):
    from dm_control import mjcf
    from dm_control.locomotion.arenas import floors
    from dm_control.locomotion.tasks.reference_pose import utils
    from dm_control.locomotion.walkers import cmu_humanoid

    lib = MotionLibrary(walker_version="2019")
    f = {k: v.double().numpy() for k, v in lib.fields.items()}
    arena = floors.Floor()
    w19 = utils.add_walker(cmu_humanoid.CMUHumanoidPositionControlled, arena)
    physics = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
    data = mujoco.MjData(walker.model)
    for t in (0, 200, 517):
        utils.set_walker(physics, w19, np.concatenate([f["position"][t], f["quaternion"][t], f["joints"][t]]), np.zeros(62))
        mujoco.mj_kinematics(physics.model.ptr, physics.data.ptr)
        stored = np.delete(f["body_positions"][t].reshape(31, 3), 16, 0)  # the 2019 walker has no face body
        np.testing.assert_allclose(physics.bind(w19.mocap_tracking_bodies).xpos, stored, atol=1e-5)
        _fk(walker, data, f, t)
        assert np.abs(data.xpos[walker.tracking_body_ids] - f["body_positions"][t].reshape(31, 3)).max() > 0.1


# ---- AMP features


def test_amp_features_hand_computed():
    half = np.sqrt(0.5)
    yaw90 = torch.tensor([[half, 0.0, 0.0, half]])  # root x axis points along world y
    ee = torch.tensor([[[0.0, 1.0, 1.0], [0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 0.0, 0.0]]])
    phi = amp_features(torch.tensor([[0.0, 0.0, 1.0]]), yaw90, torch.full((1, 56), 0.5), torch.full((1, 56), -2.0),
                       torch.tensor([[1.0, 0.0, 0.0]]), torch.tensor([[0.0, 0.0, 3.0]]), ee)
    assert phi.shape == (1, AMP_FEATURE_DIM)
    expect = [1.0, 0, 0, -1, 0, -1, 0, 0, 0, 3] + [0.5] * 56 + [-2.0] * 56 + [1, 0, 0, 0, 0, 0, 0, -1, 0, 0, 0, -1]
    np.testing.assert_allclose(phi[0].numpy(), expect, atol=1e-6)
    out = amp_features(*(x.numpy() for x in (torch.zeros(2, 3), torch.tensor([[1.0, 0, 0, 0]] * 2), torch.zeros(2, 56),
                                              torch.zeros(2, 56), torch.zeros(2, 3), torch.zeros(2, 3), torch.zeros(2, 12))))
    assert isinstance(out, np.ndarray) and out.shape == (2, AMP_FEATURE_DIM) and out.dtype == np.float32
    with pytest.raises(ValueError, match="joints must have last dim 56"):
        amp_features(torch.zeros(1, 3), yaw90, torch.zeros(1, 55), torch.zeros(1, 56), torch.zeros(1, 3),
                     torch.zeros(1, 3), ee)


def test_library_amp_features_equal_physics_state(walker, library):
    """phi of reference frames == phi of the same state set in MuJoCo (world velocities from qvel and xmat)."""
    data = mujoco.MjData(walker.model)
    clip, t = library.sample(6, generator=torch.Generator().manual_seed(3), horizon=1)
    f = library.frame(clip, t)
    rows = []
    for i in range(6):
        g = {k: v[i].double().numpy() for k, v in f.items()}
        set_pose(walker, data, g["position"], g["quaternion"], g["joints"], g["velocity"], g["angular_velocity"], g["joints_velocity"])
        rot = data.xmat[walker.root_body_id].reshape(3, 3)
        qvel = data.qvel[walker.root_dofadr]
        rows.append(amp_features(data.qpos[walker.root_qposadr[:3]], data.qpos[walker.root_qposadr[3:]],
                                 data.qpos[walker.joint_qposadr], data.qvel[walker.joint_dofadr],
                                 qvel[:3], rot @ qvel[3:], data.xpos[walker.end_effector_body_ids]))
    np.testing.assert_allclose(np.stack(rows), library.amp_features_at(clip, t).numpy(), atol=2e-4)


def test_sample_amp_pairs_are_consecutive_frames(library):
    phi_t, phi_t1 = library.sample_amp_pairs(64, generator=torch.Generator().manual_seed(5))
    clip, t = library.sample(64, generator=torch.Generator().manual_seed(5), horizon=1)
    assert phi_t.dtype == torch.float32 and phi_t.shape == phi_t1.shape == (64, AMP_FEATURE_DIM)
    assert torch.equal(phi_t, library.amp_features_at(clip, t))
    assert torch.equal(phi_t1, library.amp_features_at(clip, t + 1))


def test_reference_features_shapes(library):
    feats = library.reference_features(torch.tensor([0, 3]), torch.tensor([1, 2]))
    assert feats["body_positions"].shape == (2, 31, 3) and feats["body_quaternions"].shape == (2, 31, 4)
    assert feats["appendages"].shape == (2, 5, 3) and feats["end_effectors"].shape == (2, 4, 3)
    assert feats["joints"].shape == (2, 56)


def test_quat_to_matrix_matches_mujoco():
    q = torch.randn(5, 4, dtype=torch.float64)
    for i in range(5):
        m = np.zeros(9)
        mujoco.mju_quat2Mat(m, (q[i] / q[i].norm()).numpy())
        np.testing.assert_allclose(quat_to_matrix(q[i]).numpy(), m.reshape(3, 3), atol=1e-12)
