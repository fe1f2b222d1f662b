"""``env.motions`` (issue 31): a run trains on the user's motion files, records them, and refuses changed ones."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from tests.training.conftest import TINY, tiny_config


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    """Three shipped clips written as joint trajectories (.npz, clip ids walk_a..c): a user's retargeted data."""
    from torchrl_mmppo.envs.motion_io.trajectories import write_npz
    from torchrl_mmppo.envs.motions import MotionLibrary

    folder = tmp_path_factory.mktemp("motions")
    for clip, name in zip(MotionLibrary(clips=["CMU_016_22", "CMU_069_01", "CMU_016_27"]).to_clips(), "abc"):
        write_npz(folder / f"walk_{name}.npz", dataclasses.replace(clip, name=f"walk_{name}"))
    return folder


def test_clips_command_lists_a_motion_folder(imported, capsys):
    from torchrl_mmppo.__main__ import main

    assert main(["clips", "--motions", str(imported)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[1].split() == ["walk_a", "83", "2.46"] and out[2].split() == ["walk_b", "128", "3.81"]
    assert out[-1].startswith(f"3 clips, 276 frames. Train on them: --set env.motions={imported}; ")
    assert main(["clips", "--motions", str(imported / "nope.h5")]) == 2
    assert "nope.h5' does not exist" in capsys.readouterr().err


def test_clips_command_converts_a_csv_to_hdf5(tmp_path, capsys):
    from torchrl_mmppo.__main__ import main
    from torchrl_mmppo.envs.motions import MotionLibrary

    lib = MotionLibrary(clips=["CMU_016_22"])
    f = {k: v.double().numpy() for k, v in lib.fields.items()}
    rows = np.concatenate([f["position"], f["quaternion"][:, [1, 2, 3, 0]], f["joints"]], 1)  # xyzw, mjlab's order
    np.savetxt(tmp_path / "walk.csv", rows, delimiter=",")
    assert main(["clips", "--motions", str(tmp_path / "walk.csv")]) == 2
    assert "a CSV holds no frame rate: pass fps=" in capsys.readouterr().err
    saved = tmp_path / "walk.h5"
    assert main(["clips", "--motions", str(tmp_path / "walk.csv"), "--fps", str(1 / 0.03), "--save", str(saved)]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[1].split() == ["walk", "83", "2.46"] and f"--set env.motions={saved}" in out
    back = MotionLibrary.from_hdf5(saved)
    assert back.clip_ids == ["walk"] and np.array_equal(back.fields["joints"].numpy(), lib.fields["joints"].numpy())


def test_make_env_and_amp_draw_on_the_motions_library(imported):
    """The env's reference and AMP's expert pairs (``base_env.motion_library.sample_amp_pairs``) share one library."""
    from torchrl_mmppo.training.components import make_env

    cfg = tiny_config(f"env.motions={imported}", "env.eval_clips=[walk_b]")
    env = make_env(cfg.stage2, seed=0)
    library = env.base_env.motion_library
    assert library.clip_ids == ["walk_a", "walk_c"] and library.sources == [str(p) for p in sorted(imported.iterdir())]
    phi, _ = library.sample_amp_pairs(4)
    assert phi.shape == (4, 134)
    env.close()


@pytest.mark.parametrize("extra, message", [
    (["env.motions=/nowhere/walks.h5"], r"stage1.env \(motions='/nowhere/walks.h5'.*: motion path '/nowhere/walks.h5' "
                                        "does not exist"),
    (["env.clips=[CMU_016_22]"], r"stage1.env.clips=\['CMU_016_22'\]: unknown clip id\(s\) \['CMU_016_22'\]; available: \['walk_a', "),
    (["bad"], r"field 'position' of clip 'walk_a', frame 2, column 0: 1e\+30 is beyond the plausible 100 m"),
    (["env.eval_clips=[walk_a,walk_b,walk_c]"], r"stage1.env.eval_clips holds out every clip of the library \(3 clips\), "
                                                "leaving none to train on"),
])
def test_bad_motion_data_is_refused_before_anything_is_written(imported, tmp_path, extra, message):
    from torchrl_mmppo.envs.motion_io.trajectories import write_npz
    from torchrl_mmppo.envs.motions import MotionLibrary
    from torchrl_mmppo.training import train_run
    from torchrl_mmppo.training.config import ConfigError

    overrides = [o for o in extra if "=" in o]
    if "bad" in extra:
        clip = MotionLibrary(clips=["CMU_016_22"]).to_clips()[0]
        clip.fields["position"][2, 0] = 1e30
        write_npz(tmp_path / "walk_a.npz", dataclasses.replace(clip, name="walk_a"))
        overrides.append(f"env.motions={tmp_path / 'walk_a.npz'}")
    elif not any(o.startswith("env.motions") for o in overrides):
        overrides.append(f"env.motions={imported}")
    root = tmp_path / "run"
    with pytest.raises(ConfigError, match=message):
        train_run(preset="smoke", out=root, overrides=TINY + overrides)
    assert not root.exists()


def test_a_run_trains_on_imported_trajectories_and_refuses_changed_files(imported, tmp_path, capsys):
    """Both smoke stages on three imported clips (one held out); run.json records every file's sha256, the
    export copies the record and play runs on the same clips; eval, export, play and --resume refuse once a
    file changed or went missing, naming it."""
    from torchrl_mmppo.__main__ import main
    from torchrl_mmppo.deploy.export import export_policy
    from torchrl_mmppo.deploy.playback import play
    from torchrl_mmppo.envs.motion_io import MotionFileError, file_sha256
    from torchrl_mmppo.training import train_run
    from torchrl_mmppo.training.run import RunError, evaluate_run

    folder = tmp_path / "motions"
    folder.mkdir()
    for f in imported.iterdir():
        (folder / f.name).write_bytes(f.read_bytes())
    root = tmp_path / "run"
    train_run(preset="smoke", out=root, overrides=TINY + [f"env.motions={folder}", "env.eval_clips=[walk_c]",
                                                          "run.render_steps=2", "run.eval_max_steps=5"])
    record = json.loads((root / "run.json").read_text())["motions"]
    assert [(r["path"], r["sha256"]) for r in record] == [(str(f), file_sha256(f)) for f in sorted(folder.iterdir())]
    ev = json.loads((root / "stage2" / "eval.json").read_text())
    assert {k: v["split"] for k, v in ev["per_clip"].items()} == {"walk_a": "train", "walk_b": "train", "walk_c": "held_out"}

    with pytest.raises(RunError, match=r"stage2.env.motions .* cannot change on resume"):
        train_run(resume=root, overrides=[f"stage2.env.motions={imported}"])
    export = tmp_path / "export"
    meta = json.loads(export_policy(root, export).read_text())
    assert meta["motions"] == record and meta["env"]["motions"] == str(folder)
    played, _, _ = play(export, episodes=1, max_steps=3, render=False, baseline=False, out=tmp_path / "play")
    assert sorted(played["per_clip"]) == ["walk_a", "walk_b", "walk_c"]

    changed = folder / "walk_b.npz"
    data = dict(np.load(changed))
    data["qpos"][:, 0] += 0.01
    np.savez(changed, **data)
    with pytest.raises(RunError, match=rf"eval: motion file '{changed}' changed since the run was trained \(sha256 "):
        evaluate_run(root)
    with pytest.raises(MotionFileError, match=rf"'{changed}' changed"):
        export_policy(root, tmp_path / "export2")
    with pytest.raises(MotionFileError, match=rf"'{changed}' changed .*{export / 'policy.json'} records"):
        play(export, episodes=1, max_steps=3, render=False, baseline=False, out=tmp_path / "play2")
    with pytest.raises(RunError, match=rf"--resume '{root}': motion file '{changed}' changed"):
        train_run(resume=root, overrides=["stage2.iterations=3"])
    changed.unlink()
    assert main(["eval", str(root)]) == 2
    assert f"motion file '{changed}' (recorded in {root / 'run.json'}) is missing: restore it" in capsys.readouterr().err
