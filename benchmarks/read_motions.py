"""Reading motion files: a 100-clip dm_control HDF5 file, and joint trajectories, into a MotionLibrary.

    python benchmarks/read_motions.py [--json PATH] [--clips 100] [--repeats 3] [--quick]

The HDF5 file is synthesised from the 36 shipped clips, written again and again under new ids
(``CMU_016_22``, ..., ``CMU_016_22_r1``, ...) until it holds ``--clips`` clips, with
:meth:`~torchrl_mmppo.envs.motions.MotionLibrary.save_hdf5`, into a temporary folder. Timed, interleaved
round by round:

* ``read_hdf5``: :func:`~torchrl_mmppo.envs.motion_io.hdf5.read_hdf5` (h5py, one read per dataset, every
  check of :func:`~torchrl_mmppo.envs.motion_io.checks.check_clip`);
* ``from_hdf5``: the same plus building the library (concatenation, AMP features of every frame);
* ``dm_control loader``: dm_control's ``HDF5TrajectoryLoader`` ``get_trajectory(id).as_dict()`` on every
  clip (one protobuf per frame: the oracle of the tests, and what a dm_control user reads with);
* ``from_trajectories``: the shipped clips as ``.npz`` joint trajectories at their native rate, imported
  (forward kinematics of every frame on the walker), scaled to ``--clips`` clips.

Prints a table (seconds, clips/s, frames/s) and writes the JSON when asked. ``--quick``: 10 clips, one
repeat (the smoke test's size).
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.common import format_table, interleaved_times, load_average, machine_info, report  # noqa: E402


def synthetic_clips(n: int):
    """``n`` clips: the shipped ones in order, then again under ids suffixed ``_r1``, ``_r2``, ..."""
    from torchrl_mmppo.envs.motions import MotionLibrary

    shipped = MotionLibrary().to_clips()
    return [dataclasses.replace(shipped[i % len(shipped)],
                                name=shipped[i % len(shipped)].name + (f"_r{i // len(shipped)}" if i >= len(shipped) else ""))
            for i in range(n)]


def _dm_control_read(path: str) -> None:
    from dm_control.locomotion.mocap import loader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        dm = loader.HDF5TrajectoryLoader(path)
        for key in dm.keys():
            dm.get_trajectory(key).as_dict()


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", default=None, help="write the results here")
    parser.add_argument("--clips", type=int, default=100, help="clips in the synthetic HDF5 file")
    parser.add_argument("--repeats", type=int, default=3, help="timed rounds (the median is reported)")
    parser.add_argument("--quick", action="store_true", help="10 clips, one repeat")
    args = parser.parse_args(argv)
    if args.quick:
        args.clips, args.repeats = 10, 1
    load = load_average()
    from torchrl_mmppo.envs.motion_io.hdf5 import read_hdf5, write_hdf5
    from torchrl_mmppo.envs.motion_io.trajectories import write_npz
    from torchrl_mmppo.envs.motions import MotionLibrary

    clips = synthetic_clips(args.clips)
    frames = sum(c.num_frames for c in clips)
    with tempfile.TemporaryDirectory() as tmp:
        h5 = str(Path(tmp) / "motions.h5")
        write_hdf5(h5, clips)
        shipped = clips[:min(len(clips), 36)]
        npz = [str(Path(tmp) / f"{c.name}.npz") for c in shipped]
        for c, p in zip(shipped, npz):
            write_npz(p, c)
        file_mb = Path(h5).stat().st_size / 2**20
        timings = interleaved_times(
            {"read_hdf5": lambda: read_hdf5(h5), "from_hdf5": lambda: MotionLibrary.from_hdf5(h5),
             "dm_control loader": lambda: _dm_control_read(h5),
             "from_trajectories": lambda: MotionLibrary.from_trajectories(npz)},
            warmup={"read_hdf5": 1}, repeats={k: args.repeats for k in
                                             ("read_hdf5", "from_hdf5", "dm_control loader", "from_trajectories")})
    scale = {"from_trajectories": len(clips) / len(shipped)}
    npz_frames = sum(c.num_frames for c in shipped)
    rows, results = [], {}
    for name, t in timings.items():
        seconds = t["median_s"] * scale.get(name, 1.0)
        n_frames = frames if name not in scale else npz_frames * scale[name]
        results[name] = {"seconds": seconds, "clips_per_s": len(clips) / seconds, "frames_per_s": n_frames / seconds,
                         "timing": t, "scaled_from_clips": len(shipped) if name in scale else None}
        rows.append([name, seconds, len(clips) / seconds, round(n_frames / seconds)])
    text = (f"{len(clips)} clips, {frames} frames ({frames * 0.03 / 60:.1f} min of motion), HDF5 file {file_mb:.1f} MB\n"
            + format_table(["reader", "seconds", "clips/s", "frames/s"], rows)
            + f"\nfrom_trajectories: {len(shipped)} .npz files timed, scaled to {len(clips)} clips")
    payload = {"config": {"clips": len(clips), "frames": frames, "file_mb": file_mb, "repeats": args.repeats},
               "results": results, "machine": machine_info(load)}
    return report(payload, args.json, text)


if __name__ == "__main__":
    main()
