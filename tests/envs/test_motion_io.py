"""Motion sources (issue 31): dm_control's HDF5 files, read against dm_control's own loader as the oracle,
written and read back, and joint trajectories imported by forward kinematics."""
import os
import shutil
import struct
import warnings

import mujoco
import numpy as np
import pytest
import torch

from torchrl_mmppo.envs.motion_io import read_motions
from torchrl_mmppo.envs.motion_io.hdf5 import read_hdf5, read_walker_fields
from torchrl_mmppo.envs.motion_io.trajectories import JOINT_SPEED_LIMIT, read_trajectory, resample_qpos, write_npz
from torchrl_mmppo.envs.motions import MotionLibrary

h5py = pytest.importorskip("h5py")


def _dm_loader(path):
    from dm_control.locomotion.mocap import loader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # protobuf's label() inside dm_control's loader
        return loader.HDF5TrajectoryLoader(path)


def _as_dict(dm, key):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return dm.get_trajectory(key).as_dict()


@pytest.fixture(scope="module")
def test_trajectories():
    from dm_control.locomotion.mocap import loader

    return os.path.join(os.path.dirname(loader.__file__), "test_trajectories.h5")


@pytest.fixture(scope="module")
def shipped_h5(tmp_path_factory, library):
    path = str(tmp_path_factory.mktemp("h5") / "walk_tiny.h5")
    library.save_hdf5(path)
    return path


def _qpos(fields):
    return np.concatenate([fields["position"], fields["quaternion"], fields["joints"]], 1).astype(np.float64)


# ---- dm_control's HDF5 files, against dm_control's loader


def test_reader_equals_dm_control_loader_on_test_trajectories(test_trajectories):
    ours = read_walker_fields(test_trajectories)
    dm = _dm_loader(test_trajectories)
    assert sorted(ours) == list(dm.keys()) == ["cmuv2019_001", "cmuv2019_002"]
    for key in dm.keys():
        want = _as_dict(dm, key)
        for name, value in ours[key].items():
            oracle = want[f"walker/{name}"]
            assert value.dtype == oracle.dtype and np.array_equal(value, oracle.reshape(len(oracle), -1)), (key, name)


def _edited_copy(src, dst, edit):
    shutil.copy(src, dst)
    with h5py.File(dst, "r+") as f:
        for key in f:
            edit(f[key])
    return str(dst)


def test_test_trajectories_refusals_name_clip_and_reason(test_trajectories, tmp_path):
    """dm_control's test file is a 2019-walker file with props and dt 0.05 s: each is refused in turn."""
    with pytest.raises(ValueError, match=r"clip 'cmuv2019_001' is fitted to walker model 1 \(CMU_2019\), not the 2020 "
                                         r".*pass walker_version='2019'"):
        MotionLibrary.from_hdf5(test_trajectories)
    with pytest.raises(ValueError, match=r"clip 'cmuv2019_001' has 1 prop\(s\) \(prop_0\); .*choose clips without props"):
        MotionLibrary.from_hdf5(test_trajectories, walker_version="2019")
    no_props = _edited_copy(test_trajectories, tmp_path / "no_props.h5", lambda g: g["props"].pop("prop_0"))
    with pytest.raises(ValueError, match=r"clip 'cmuv2019_001' has dt 0.05 s, but the env steps 0.03 s: .*fps=20 "
                                         r".*from_trajectories, which resamples"):
        MotionLibrary.from_hdf5(no_props, walker_version="2019")
    dt_ok = _edited_copy(no_props, tmp_path / "dt.h5", lambda g: g.attrs.__setitem__("dt", 0.03))
    with pytest.raises(ValueError, match=r"clip 'cmuv2019_001': walkers/walker_0/body_positions has shape \(90, 10\), "
                                         r"expected \(93, num_steps=10\)"):
        MotionLibrary.from_hdf5(dt_ok, walker_version="2019")


def test_round_trip_of_the_shipped_clips(library, shipped_h5):
    """Written to HDF5 and read back by dm_control's loader and by ours: the EPMOCAP fields, exactly."""
    dm = _dm_loader(shipped_h5)
    ours = MotionLibrary.from_hdf5(shipped_h5)
    assert list(dm.keys()) == ours.clip_ids == library.clip_ids
    for name in library.fields:
        assert torch.equal(ours.fields[name], library.fields[name]), name
    for c, key in enumerate(library.clip_ids):
        s, n = int(library.starts[c]), int(library.lengths[c])
        want = _as_dict(dm, key)
        for name, value in library.fields.items():
            oracle = want[f"walker/{name}"]
            assert np.array_equal(oracle.reshape(n, -1), value[s:s + n].double().numpy()), (key, name)
    assert ours.sources == [shipped_h5]


def test_env_on_the_hdf5_library_steps_bit_identically(library, shipped_h5):
    from torchrl_mmppo.envs import MimicTask

    tasks = [MimicTask(num_envs=3, motion_library=lib, seed=0, nthread=1)
             for lib in (library, MotionLibrary.from_hdf5(shipped_h5))]
    obs = [t.reset() for t in tasks]
    for _ in range(4):
        for a, b in zip(obs[0].values(), obs[1].values()):
            assert torch.equal(a, b)
        out = [t.step(t.reference_action()) for t in tasks]
        obs = [o[0] for o in out]
        assert torch.equal(out[0][1], out[1][1])


def test_subsets(shipped_h5):
    assert MotionLibrary.from_hdf5(shipped_h5, subset="walk_tiny").num_clips == 36
    with pytest.raises(KeyError, match=r"lacks 32 of the 50 clips of subset 'run_jump_tiny' .*full cmu_2020 file"):
        MotionLibrary.from_hdf5(shipped_h5, subset="run_jump_tiny")
    with pytest.raises(ValueError, match=r"unknown subset 'walk_small': dm_control's cmu_subsets names \['all', "):
        MotionLibrary.from_hdf5(shipped_h5, subset="walk_small")
    with pytest.raises(ValueError, match="not both"):
        MotionLibrary.from_hdf5(shipped_h5, clips=["CMU_016_22"], subset="walk_tiny")


def test_hdf5_bad_inputs_name_file_clip_and_fix(shipped_h5, tmp_path):
    with pytest.raises(FileNotFoundError, match="'nope.h5' does not exist: .*'Your own clips'"):
        MotionLibrary.from_hdf5("nope.h5")
    (tmp_path / "text.h5").write_text("not hdf5")
    with pytest.raises(ValueError, match="is not an HDF5 file"):
        MotionLibrary.from_hdf5(tmp_path / "text.h5")
    with pytest.raises(KeyError, match=r"holds no clip 'CMU_999_99': .*clips --motions"):
        MotionLibrary.from_hdf5(shipped_h5, clips=["CMU_999_99"])
    bare = tmp_path / "bare.h5"
    with h5py.File(bare, "w") as f:
        f.create_group("CMU_001_01").attrs["num_steps"] = 3
    with pytest.raises(ValueError, match="clip 'CMU_001_01' has no walkers/walker_0 group: not a dm_control mocap file"):
        MotionLibrary.from_hdf5(bare)
    model0 = _edited_copy(shipped_h5, tmp_path / "m0.h5", lambda g: g["walkers/walker_0"].attrs.__setitem__("model", 0))
    with pytest.raises(ValueError, match=r"clip 'CMU_016_22' is fitted to walker model 0 \(UNSPECIFIED\)"):
        MotionLibrary.from_hdf5(model0)
    with pytest.raises(FileExistsError, match="overwrite=True"):
        MotionLibrary(clips=["CMU_016_22"]).save_hdf5(shipped_h5)


# ---- joint trajectories


def test_shipped_velocity_convention(library):
    """The shipped velocities are forward differences of the pose (angular: mju_subQuat, root frame), joint
    speeds clipped to +-20 rad/s (9 entries of the 36 clips exceed it), to float32 rounding."""
    clipped = 0
    for clip in library.to_clips():
        f = {k: v.astype(np.float64) for k, v in clip.fields.items()}
        fd = np.diff(f["joints"], axis=0) / clip.dt
        clipped += int((np.abs(fd) > JOINT_SPEED_LIMIT).sum())
        np.testing.assert_allclose(f["joints_velocity"][:-1], np.clip(fd, -20, 20), atol=1e-5)
        np.testing.assert_allclose(f["velocity"][:-1], np.diff(f["position"], axis=0) / clip.dt, atol=2e-5)
        d = np.zeros(3)
        for t in range(clip.num_frames - 1):
            mujoco.mju_subQuat(d, f["quaternion"][t + 1], f["quaternion"][t])
            np.testing.assert_allclose(f["angular_velocity"][t], d / clip.dt, atol=1e-5)
    assert clipped == 9


@pytest.fixture(scope="module")
def native_import(library, tmp_path_factory):
    """Every shipped clip's qpos written as a .npz at the native 1/0.03 fps, imported again."""
    folder = tmp_path_factory.mktemp("npz")
    for clip in library.to_clips():
        write_npz(folder / f"{clip.name}.npz", clip)
    return MotionLibrary.from_motions(folder), str(folder)


def test_import_at_the_native_rate_reproduces_the_stored_fields(library, walker, native_import):
    """< 0.1 mm on every body but face (< 3 mm, as FK on the shipped clips: dm_control moved it); velocities
    within the float32 rounding of the shipped ones' own forward differences (test above)."""
    imported = native_import[0]
    assert imported.clip_ids == library.clip_ids and torch.equal(imported.lengths, library.lengths)
    face = walker.tracking_body_names.index("face")
    n = imported.total_frames
    err = (imported.fields["body_positions"] - library.fields["body_positions"]).double().reshape(n, 31, 3).norm(dim=-1)
    assert np.delete(err.numpy(), face, 1).max() < 1e-4 and err[:, face].max() < 3e-3
    for name, atol in (("end_effectors", 1e-4), ("appendages", 1e-4)):
        torch.testing.assert_close(imported.fields[name], library.fields[name], atol=atol, rtol=0)
    dots = (imported.fields["body_quaternions"] * library.fields["body_quaternions"]).reshape(n, 31, 4).sum(-1)
    assert dots.abs().min() > 1 - 1e-6
    not_last = torch.ones(n, dtype=torch.bool)
    not_last[library.starts + library.lengths - 1] = False
    for name, atol in (("velocity", 2e-5), ("angular_velocity", 1e-5), ("joints_velocity", 1e-5)):
        torch.testing.assert_close(imported.fields[name][not_last], library.fields[name][not_last], atol=atol, rtol=0)
    for name in ("position", "joints"):
        assert torch.equal(imported.fields[name], library.fields[name])
    torch.testing.assert_close(imported.fields["quaternion"], library.fields["quaternion"], atol=1e-7, rtol=0)  # renormalised


@pytest.mark.parametrize("fps, fmt, body_p99, body_max", [(30.0, "npz", 10e-3, 60e-3), (120.0, "csv", 4e-3, 15e-3)])
def test_import_after_resampling(library, walker, tmp_path, fps, fmt, body_p99, body_max):
    """Shipped poses resampled to ``fps`` (the export), imported back to 0.03 s: two linear interpolations,
    each off by up to h^2/8 * |acceleration| (h = 1/fps). Measured (mm) at 30 / 120 fps: median 0.58 / 0.15,
    p99 6.7 / 2.7, max 48 / 10.4, the max at ltoes where a toe joint jumps 0.44 rad in one frame; the root
    follows within 4 mm. The bounds sit above these, by the margin of one more clip's worth of data. Root speeds
    then differ by 0.1 / 0.03 m/s (p99), within the bound the forward-difference convention implies."""
    errors = []
    for clip in library.to_clips()[::5]:
        f = {k: v.astype(np.float64) for k, v in clip.fields.items()}
        q = resample_qpos(_qpos(f), fps=1 / clip.dt, dt=1 / fps)
        path = tmp_path / f"{clip.name}.{fmt}"
        if fmt == "npz":
            np.savez(path, qpos=q, fps=fps)
            got = MotionLibrary.from_trajectories(path)
        else:
            np.savetxt(path, np.concatenate([q[:, :3], q[:, [4, 5, 6, 3]], q[:, 7:]], 1), delimiter=",")
            got = MotionLibrary.from_trajectories(path, fps=fps, quat_order="xyzw")
        n = got.total_frames
        assert got.clip_ids == [clip.name] and n in (clip.num_frames, clip.num_frames - 1)
        g = {k: v.double().numpy() for k, v in got.fields.items()}
        errors.append(np.linalg.norm((g["body_positions"] - f["body_positions"][:n]).reshape(n, 31, 3), axis=-1).ravel())
        # both velocities are forward differences (clipped alike for joints), so they differ by at most twice
        # the largest pose difference over one step, plus the float32 rounding of the stored ones
        for vel, pose, atol in (("velocity", "position", 2e-5), ("joints_velocity", "joints", 1e-5)):
            bound = 2 * np.abs(g[pose] - f[pose][:n]).max() / clip.dt + atol
            assert np.abs(g[vel][:n - 1] - f[vel][:n - 1]).max() <= bound, (clip.name, vel)
    errors = np.concatenate(errors)
    assert np.quantile(errors, 0.99) < body_p99 and errors.max() < body_max


def test_csv_quaternion_order(library, tmp_path):
    f = {k: v.double().numpy() for k, v in MotionLibrary(clips=["CMU_016_22"]).fields.items()}
    q = _qpos(f)
    np.savetxt(tmp_path / "wxyz.csv", q, delimiter=",")
    np.savetxt(tmp_path / "xyzw.csv", np.concatenate([q[:, :3], q[:, [4, 5, 6, 3]], q[:, 7:]], 1), delimiter=",")
    a = MotionLibrary.from_trajectories(tmp_path / "wxyz.csv", fps=1 / 0.03, quat_order="wxyz")
    b = MotionLibrary.from_trajectories(tmp_path / "xyzw.csv", fps=1 / 0.03)
    assert torch.equal(a.fields["body_positions"], b.fields["body_positions"])
    with pytest.raises(ValueError, match=r"quat_order must be one of \('xyzw', 'wxyz'\)"):
        MotionLibrary.from_trajectories(tmp_path / "wxyz.csv", fps=30.0, quat_order="qxyz")


def test_trajectory_bad_inputs_name_file_clip_and_fix(library, tmp_path):
    q = _qpos({k: v.double().numpy() for k, v in MotionLibrary(clips=["CMU_016_22"]).fields.items()})
    cases = {
        "narrow.npz": (dict(qpos=q[:, :61], fps=30.0), r"clip 'narrow': qpos has shape \(83, 61\), expected \[T, 63\]"),
        "nofps.npz": (dict(qpos=q), r"clip 'nofps': the .npz lacks 'fps' .*numpy.savez"),
        "nan.npz": (dict(qpos=np.where(np.arange(63) == 9, np.nan, q), fps=30.0),
                    r"non-finite values \(first at frame 0, column 9\)"),
        "quat.npz": (dict(qpos=q * np.r_[np.ones(3), 2 * np.ones(4), np.ones(56)], fps=30.0),
                     "the root quaternion of frame 0 has norm 2"),
    }
    for name, (arrays, message) in cases.items():
        np.savez(tmp_path / name, **arrays)
        with pytest.raises(ValueError, match=message):
            MotionLibrary.from_trajectories(tmp_path / name)
    np.savetxt(tmp_path / "walk.csv", q, delimiter=",")
    with pytest.raises(ValueError, match="clip 'walk': a CSV holds no frame rate: pass fps="):
        MotionLibrary.from_trajectories(tmp_path / "walk.csv")
    (tmp_path / "junk.npz").write_text("junk")
    with pytest.raises(ValueError, match="is not a .npz joint trajectory"):
        MotionLibrary.from_trajectories(tmp_path / "junk.npz")
    with pytest.raises(FileNotFoundError, match="'missing.npz' does not exist"):
        MotionLibrary.from_trajectories("missing.npz")
    np.savez(tmp_path / "fps.npz", qpos=q, fps=30.0)
    with pytest.raises(ValueError, match="fps=60 was passed but the file stores fps=30"):
        read_trajectory(tmp_path / "fps.npz", fps=60.0)
    assert MotionLibrary.from_trajectories(tmp_path / "fps.npz", fps=60.0).num_clips == 1  # fps= is the CSVs' rate


# ---- the value checks run on every reader


def _write_epmocap(path, clip):
    """One clip in EPMOCAP1 (the format of tests/envs/test_motions.py's writer)."""
    name = clip.name.encode()
    out = [b"EPMOCAP1", struct.pack("<I", 1), struct.pack("<I", len(name)), name,
           struct.pack("<IdI", clip.num_frames, clip.dt, len(clip.fields))]
    for fname, value in clip.fields.items():
        out += [struct.pack("<I", len(fname)), fname.encode(), struct.pack("<I", value.shape[1]), value.astype("<f4").tobytes()]
    path.write_bytes(b"".join(out))


def _far_root(fields):
    fields["position"][3, 0] = 1e30


@pytest.mark.parametrize("reader", ["epmocap", "hdf5", "npz"])
def test_value_checks_run_on_every_reader(library, tmp_path, reader):
    """A root 1e30 m away (and, for the trajectory importer, a joint outside its range) is refused by each reader."""
    clip = MotionLibrary(clips=["CMU_016_22"]).to_clips()[0]
    fields = {k: v.copy() for k, v in clip.fields.items()}
    _far_root(fields)
    bad = type(clip)(name=clip.name, dt=clip.dt, fields=fields)
    path = tmp_path / ("bad." + {"epmocap": "bin", "hdf5": "h5", "npz": "npz"}[reader])
    if reader == "epmocap":
        _write_epmocap(path, bad)
    elif reader == "hdf5":
        from torchrl_mmppo.envs.motion_io.hdf5 import write_hdf5

        write_hdf5(path, [bad])
    else:
        write_npz(path, bad)
    with pytest.raises(ValueError, match=r"field 'position' of clip .*'CMU_016_22'.*, frame 3, column 0: 1e\+30 is beyond "
                                         r"the plausible 100 m \(world bound"):
        read_motions(path)
    if reader == "npz":
        joints = {k: v.copy() for k, v in clip.fields.items()}
        joints["joints"][4, 0] = 3.0
        write_npz(tmp_path / "joint.npz", type(clip)(name="j", dt=clip.dt, fields=joints))
        with pytest.raises(ValueError, match=r"field 'joints' of clip 'j', frame \d+, column 0: 3 is outside the joint's range"):
            read_motions(tmp_path / "joint.npz")


def test_folder_of_motion_files_and_duplicate_ids(native_import, shipped_h5, tmp_path):
    lib, folder = native_import
    assert lib.num_clips == 36 and len(lib.sources) == 36
    shutil.copy(shipped_h5, os.path.join(folder, "walk_tiny.h5"))
    try:
        with pytest.raises(ValueError, match=r"clip id 'CMU_016_22' is in both .*CMU_016_22.npz' and .*walk_tiny.h5'"):
            read_motions(folder)
    finally:
        os.unlink(os.path.join(folder, "walk_tiny.h5"))
    (tmp_path / "x.csv").write_text("1,2")
    with pytest.raises(ValueError, match="a CSV holds no frame rate: convert it with `python -m torchrl_mmppo clips --motions"):
        read_motions(tmp_path / "x.csv")
    assert read_hdf5(shipped_h5, clips=["CMU_069_01"])[0].num_frames == 128
    from torchrl_mmppo.envs.motions import assets_dir

    with pytest.raises(ValueError, match="mocap_2019.bin' holds clips fitted to the 2019 CMU walker, not 2020"):
        read_motions(os.path.join(assets_dir(), "mocap_2019.bin"))
