"""dm_control's HDF5 mocap files (the ``cmu_2020`` file and its like): :func:`read_hdf5` and :func:`write_hdf5`.

The layout is the one dm_control's ``HDF5TrajectoryLoader`` reads (``dm_control/locomotion/mocap/loader.py``):
one group per clip, named by its id, with attributes ``num_steps`` and ``dt`` (and ``year``, ``month``,
``day``); ``walkers/walker_0`` with attributes ``name``, ``model`` (``mocap_pb2.Walker.Model``: 1 is the
2019 CMU humanoid, 4 the V2020 one), ``mass``, ``end_effector_names``, ``appendage_names``, subgroups
``scaling`` / ``markers`` (possibly empty), and one dataset per pose field (:data:`FIELD_DIMS`) stored
feature-major ``(dim, num_steps)``; ``props/prop_<i>`` for props. This module reads it with h5py in one
read per dataset (dm_control's loader builds one protobuf per frame and is slow; it is the tests' oracle).

What the env cannot use is refused, naming the file, the clip and the fix: a walker model other than the
requested one (the V2020 walker by default; the 2019 one is opt-in), a clip with props, a ``dt`` other
than the env's 0.03 s control step (refused, not resampled: export the clip's qpos and re-import it with
:func:`~torchrl_mmppo.envs.motion_io.trajectories.read_trajectories`, which resamples), more than one
walker, a field of the wrong shape, and every value :func:`check_clip` refuses.
"""
from __future__ import annotations

import os
import tempfile
from collections.abc import Sequence

import numpy as np

from torchrl_mmppo.envs.motion_io.checks import check_clip
from torchrl_mmppo.envs.motion_io.clip import CONTROL_DT, FIELD_DIMS, MotionClip

__all__ = ["WALKER_MODELS", "read_hdf5", "read_walker_fields", "subset_ids", "write_hdf5", "hdf5_clip_ids"]

#: ``walkers/walker_0`` attribute ``model`` of each walker version (dm_control's ``mocap_pb2.Walker.Model``).
WALKER_MODELS = {"2019": 1, "2020": 4}
_MODEL_NAMES = {0: "UNSPECIFIED", 1: "CMU_2019", 4: "CMU_2020"}
#: ``dt`` may differ from :data:`CONTROL_DT` by this much (s): float64 noise of ``0.03``.
DT_TOLERANCE = 1e-9


def _h5py():
    try:
        import h5py
    except ImportError as err:
        raise ImportError("reading dm_control's HDF5 mocap files needs h5py: `pip install h5py`") from err
    return h5py


def _open(path: str):
    h5py = _h5py()
    if not os.path.exists(path):
        raise FileNotFoundError(f"motion file {path!r} does not exist: pass the path of a dm_control mocap HDF5 file "
                                "(docs/data.md, 'Your own clips', says where to download one)")
    if not h5py.is_hdf5(path):
        raise ValueError(f"{path!r} is not an HDF5 file: pass a dm_control mocap .h5 file, or a .npz / .csv joint "
                         "trajectory (docs/data.md, 'Your own clips')")
    return h5py.File(path, mode="r")


def subset_ids(subset: str) -> tuple[str, ...]:
    """The clip ids of one of dm_control's ``cmu_subsets`` (``walk_tiny``, ``run_jump_tiny``, ``get_up``,
    ``locomotion_small``, ``all``).

    Example:
        >>> len(subset_ids("walk_tiny")), subset_ids("walk_tiny")[0]
        (36, 'CMU_016_22')
    """
    from torchrl_mmppo._gl import quiet_glfw_probe

    with quiet_glfw_probe():
        from dm_control.locomotion.tasks.reference_pose import cmu_subsets

    subsets = cmu_subsets.CMU_SUBSETS_DICT
    if subset not in subsets:
        raise ValueError(f"unknown subset {subset!r}: dm_control's cmu_subsets names {sorted(subsets)}")
    collection = subsets[subset]
    if collection.end_steps is not None or any(collection.start_steps):
        raise ValueError(f"subset {subset!r} crops its clips (start_steps / end_steps), which this reader does not do")
    return tuple(collection.ids)


def hdf5_clip_ids(path) -> list[str]:
    """The clip ids of a dm_control mocap HDF5 file, sorted (as ``HDF5TrajectoryLoader.keys()``).

    Example:
        >>> from dm_control.locomotion.mocap import loader
        >>> import os
        >>> hdf5_clip_ids(os.path.join(os.path.dirname(loader.__file__), "test_trajectories.h5"))
        ['cmuv2019_001', 'cmuv2019_002']
    """
    with _open(os.fspath(path)) as f:
        return sorted(f.keys())


def _choose(path: str, available: list[str], clips: Sequence[str] | None, subset: str | None) -> list[str]:
    if clips is not None and subset is not None:
        raise ValueError(f"{path!r}: pass clips=[...] or subset=..., not both")
    if isinstance(clips, str):
        raise TypeError(f"clips must be a list of clip ids, got the string {clips!r}")
    if subset is not None:
        try:
            wanted = subset_ids(subset)
        except ValueError as err:
            raise ValueError(f"{path!r}: {err}") from None
        missing = [c for c in wanted if c not in available]
        if missing:
            raise KeyError(f"{path!r} lacks {len(missing)} of the {len(wanted)} clips of subset {subset!r} (first: "
                           f"{missing[0]!r}): subsets name clips of dm_control's full cmu_2020 file; pass that file, "
                           f"or clips=[...] from this one's {len(available)}")
        return list(wanted)
    if clips is None:
        return available
    unknown = [c for c in clips if c not in available]
    if unknown:
        raise KeyError(f"{path!r} holds no clip {unknown[0]!r}: choose among its {len(available)} clips "
                       f"(python -m torchrl_mmppo clips --motions {path} lists them)")
    if len(set(clips)) != len(clips):
        raise ValueError(f"clip ids must be unique, got {list(clips)}")
    return list(clips)


def _walker_group(path: str, group, clip_id: str):
    walkers = group.get("walkers")
    if walkers is None or "walker_0" not in walkers:
        raise ValueError(f"{path!r}: clip {clip_id!r} has no walkers/walker_0 group: not a dm_control mocap file "
                         "(layout of dm_control/locomotion/mocap/loader.py)")
    if len(walkers) != 1:
        raise ValueError(f"{path!r}: clip {clip_id!r} has {len(walkers)} walkers; the env tracks one: drop this clip")
    return walkers["walker_0"]


def _raw_fields(path: str, group, clip_id: str, check_dims: bool = True) -> dict:
    walker = _walker_group(path, group, clip_id)
    num_steps = int(group.attrs["num_steps"]) if "num_steps" in group.attrs else None
    fields = {}
    for name, dim in FIELD_DIMS.items():
        if name not in walker:
            raise ValueError(f"{path!r}: clip {clip_id!r} lacks the dataset walkers/walker_0/{name}")
        value = walker[name][()]
        if value.ndim != 2 or (num_steps is not None and value.shape[1] != num_steps) or (check_dims and len(value) != dim):
            raise ValueError(f"{path!r}: clip {clip_id!r}: walkers/walker_0/{name} has shape {value.shape}, expected "
                             f"({dim}, num_steps={num_steps}) (feature-major)")
        fields[name] = value.T
    return fields


def read_walker_fields(path, clips: Sequence[str] | None = None) -> dict[str, dict[str, np.ndarray]]:
    """The walker fields of a dm_control mocap HDF5 file as stored, without the env's checks.

    Returns ``{clip id: {field: float64 [num_steps, dim]}}`` (frame-major, the transpose of the
    datasets): what ``HDF5TrajectoryLoader(path).get_trajectory(id).as_dict()["walker/<field>"]`` holds,
    flattened per frame. For inspection and tests; :func:`read_hdf5` is the reader the env uses.

    Example:
        >>> from dm_control.locomotion.mocap import loader
        >>> import os
        >>> path = os.path.join(os.path.dirname(loader.__file__), "test_trajectories.h5")
        >>> f = read_walker_fields(path)
        >>> sorted(f), f["cmuv2019_001"]["joints"].shape
        (['cmuv2019_001', 'cmuv2019_002'], (10, 56))
    """
    path = os.fspath(path)
    with _open(path) as f:
        ids = _choose(path, sorted(f.keys()), clips, None)
        return {c: {k: np.asarray(v, dtype=np.float64) for k, v in _raw_fields(path, f[c], c, check_dims=False).items()} for c in ids}


def _check_usable(path: str, group, clip_id: str, walker_version: str) -> None:
    walker = _walker_group(path, group, clip_id)
    model = int(walker.attrs.get("model", 0))
    if model != WALKER_MODELS[walker_version]:
        other = {v: k for k, v in WALKER_MODELS.items()}.get(model)
        fix = (f"pass walker_version={other!r} to load it (the env simulates the V2020 walker)" if other
               else "only CMU_2020 (4) and CMU_2019 (1) files are read")
        raise ValueError(f"{path!r}: clip {clip_id!r} is fitted to walker model {model} ({_MODEL_NAMES.get(model, '?')}), "
                         f"not the {walker_version} CMU humanoid ({WALKER_MODELS[walker_version]}): {fix}")
    props = group.get("props")
    if props is not None and len(props):
        raise ValueError(f"{path!r}: clip {clip_id!r} has {len(props)} prop(s) ({', '.join(props)}); the env simulates "
                         "the walker alone: choose clips without props (clips=[...])")
    dt = float(group.attrs.get("dt", float("nan")))
    if not abs(dt - CONTROL_DT) <= DT_TOLERANCE:
        raise ValueError(f"{path!r}: clip {clip_id!r} has dt {dt:g} s, but the env steps {CONTROL_DT} s: write its qpos "
                         f"to a .npz with fps={1.0 / dt:g} and import that with MotionLibrary.from_trajectories, which "
                         "resamples")


def read_hdf5(path, clips: Sequence[str] | None = None, subset: str | None = None, walker_version: str = "2020",
              joint_range: np.ndarray | None = None) -> list[MotionClip]:
    """The clips of a dm_control mocap HDF5 file as :class:`MotionClip` s (float32), checked for the env.

    Args:
        path: the ``.h5`` file.
        clips: clip ids to read (``None``: every clip, sorted as dm_control's loader sorts them).
        subset: instead of ``clips``, one of dm_control's ``cmu_subsets`` names (:func:`subset_ids`).
        walker_version: ``"2020"`` (the walker the env simulates) or ``"2019"`` (opt-in, inspection).
        joint_range: optional ``[56, 2]`` joint limits every joint angle must respect (:func:`check_clip`).

    Raises ``FileNotFoundError`` / ``ValueError`` / ``KeyError`` naming the file, the clip and the fix
    (module docstring).

    Example:
        >>> import tempfile, os
        >>> from torchrl_mmppo.envs.motions import MotionLibrary
        >>> path = os.path.join(tempfile.mkdtemp(), "two.h5")
        >>> MotionLibrary(clips=["CMU_016_22", "CMU_069_01"]).save_hdf5(path)
        >>> [(c.name, c.num_frames) for c in read_hdf5(path)]
        [('CMU_016_22', 83), ('CMU_069_01', 128)]
    """
    path = os.fspath(path)
    if walker_version not in WALKER_MODELS:
        raise ValueError(f"walker_version must be one of {sorted(WALKER_MODELS)}, got {walker_version!r}")
    out = []
    with _open(path) as f:
        for clip_id in _choose(path, sorted(f.keys()), clips, subset):
            group = f[clip_id]
            _check_usable(path, group, clip_id, walker_version)
            fields = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in _raw_fields(path, group, clip_id).items()}
            check_clip(path, f"clip {clip_id!r}", fields, joint_range)
            out.append(MotionClip(name=clip_id, dt=CONTROL_DT, fields=fields, walker_version=walker_version))
    return out


def write_hdf5(path, clips: Sequence[MotionClip], overwrite: bool = False) -> None:
    """Write clips in dm_control's HDF5 mocap layout (readable by ``HDF5TrajectoryLoader`` and :func:`read_hdf5`).

    Fields are stored as float32, feature-major; a clip's ``walker_version`` (``None`` counts as
    ``"2020"``) sets the walker model. The file is written to a temporary name and renamed into place.

    Example:
        >>> import tempfile, os
        >>> from torchrl_mmppo.envs.motions import MotionLibrary
        >>> path = os.path.join(tempfile.mkdtemp(), "one.h5")
        >>> write_hdf5(path, MotionLibrary(clips=["CMU_016_22"]).to_clips())
        >>> hdf5_clip_ids(path)
        ['CMU_016_22']
    """
    h5py = _h5py()
    path = os.fspath(path)
    if os.path.exists(path) and not overwrite:
        raise FileExistsError(f"{path!r} exists: choose another path or pass overwrite=True")
    names = [c.name for c in clips]
    if not names or len(set(names)) != len(names):
        raise ValueError(f"write_hdf5 needs at least one clip and unique clip ids, got {names}")
    fd, tmp = tempfile.mkstemp(suffix=".h5.tmp", dir=os.path.dirname(os.path.abspath(path)))
    os.close(fd)
    try:
        with h5py.File(tmp, mode="w") as f:
            for clip in clips:
                _write_clip(f, clip)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _write_clip(f, clip: MotionClip) -> None:
    version = clip.walker_version or "2020"
    group = f.create_group(clip.name)
    group.attrs["num_steps"] = np.int64(clip.num_frames)
    group.attrs["dt"] = np.float64(clip.dt)
    walker = group.create_group("walkers").create_group("walker_0")
    walker.attrs["name"] = np.bytes_(_MODEL_NAMES[WALKER_MODELS[version]])
    walker.attrs["model"] = np.int64(WALKER_MODELS[version])
    walker.create_group("scaling")
    walker.create_group("markers")
    for name in FIELD_DIMS:
        walker.create_dataset(name, data=np.ascontiguousarray(np.asarray(clip.fields[name], dtype=np.float32).T))
    group.create_group("props")
