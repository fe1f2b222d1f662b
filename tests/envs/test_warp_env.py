"""The task on backend "warp" (MuJoCo Warp, warp's CPU device, float32) against backend "mujoco" (float64).

Same chosen starts, same actions, 10 control steps at 4 envs, in both base modes and with the root
assist (``root_assist_scale`` 1, then 0.5 from the fourth step), with a partial
reset with chosen starts halfway: physics state, every observation term, reward and the termination
flags agree. The tolerances are those of ``test_warp_physics.py`` (float32 against float64 physics:
1e-4 on positions and orientations, 1e-2 on velocities; see there) carried through the task:
position-like terms 1e-4, terms holding velocities (``*_vel``, the AMP features) 1e-2, MPJPE
(millimetres) 0.1, the reward 1e-4 (its terms are exp(-k * error) of position errors with k * error
of order 1), and the termination and truncation flags and integer diagnostics exactly. Measured
largest differences (free / fixed base): joint_pos 3.4e-5 / 2.3e-5, joint_vel 2.4e-3 / 2.4e-3,
end effectors 7e-6 / 2.2e-5, mpjpe 3.6e-3 / 1.3e-3 mm, reward 6.7e-6 / 4.0e-6; flags equal.
"""
import pytest
import torch

pytest.importorskip("mujoco_warp", reason="MuJoCo Warp missing: pip install 'torchrl-mmppo[gpu]'")

from torchrl.envs.utils import check_env_specs  # noqa: E402

from torchrl_mmppo.envs.humanoid_mimic import HumanoidMimicEnv  # noqa: E402
from torchrl_mmppo.envs.mimic_task import MimicTask  # noqa: E402

N, STEPS = 4, 10
CLIPS, FRAMES, REF_MASK = [0, 5, 11, 20], [3, 40, 10, 25], [True, True, False, True]
POS_TOL, VEL_TOL, MM_TOL, REWARD_TOL = 1e-4, 1e-2, 0.1, 1e-4


def _tasks(library, **kwargs):
    return [MimicTask(num_envs=N, motion_library=library, nthread=1, seed=0, backend=b, device="cpu", **kwargs)
            for b in ("mujoco", "warp")]


def _tol(key) -> float:
    name = key[-1] if isinstance(key, tuple) else key
    if name.endswith("_vel") or name == "amp_observation":
        return VEL_TOL
    if name.startswith("mpjpe"):
        return MM_TOL
    return POS_TOL


def _compare_obs(ref: dict, got: dict, where: str):
    assert ref.keys() == got.keys()
    for key, r in ref.items():
        g = got[key]
        assert g.shape == r.shape and g.device == torch.device("cpu"), (key, g.shape, r.shape)
        if not r.is_floating_point():
            assert torch.equal(g, r), f"{where}: {key} differs"
            continue
        err = float((g.double() - r.double()).abs().max()) if r.numel() else 0.0
        assert err < _tol(key), f"{where}: {key} differs by {err:.2e} (tolerance {_tol(key):.0e})"


def _compare_physics(ref_task, got_task, where: str):
    for name, tol in (("qpos", POS_TOL), ("qvel", VEL_TOL), ("act", POS_TOL)):
        err = float((getattr(got_task.physics, name).double() - getattr(ref_task.physics, name)).abs().max())
        assert err < tol, f"{where}: physics {name} differs by {err:.2e}"


def _actions(task, k):
    g = torch.Generator().manual_seed(k)
    return (task.reference_action().float() + 0.2 * torch.randn(N, 56, generator=g)).clamp(-1, 1)


@pytest.mark.parametrize("kwargs", [dict(fixed_base=False), dict(fixed_base=True), dict(root_assist_scale=1.0)],
                         ids=["free_base", "fixed_base", "assisted_base"])
def test_task_matches_mujoco_backend(library, kwargs):
    ref, got = _tasks(library, **kwargs)
    assert got.physics.name == "warp" and got.dtype == torch.float32
    start = dict(clip_index=CLIPS, frame_index=FRAMES, ref_mask=REF_MASK)
    _compare_obs(ref.reset(**start), got.reset(**start), "reset")
    _compare_physics(ref, got, "reset")
    for k in range(STEPS):
        a = _actions(ref, k)
        obs_r, rew_r, term_r, trunc_r, _ = ref.step(a)
        obs_g, rew_g, term_g, trunc_g, _ = got.step(a)
        where = f"step {k}"
        if "root_assist_scale" in kwargs and k == 2:  # a new scale between steps (the trainer's schedule)
            ref.root_assist_scale = got.root_assist_scale = 0.5
        _compare_physics(ref, got, where)
        _compare_obs(obs_r, obs_g, where)
        err = float((rew_g.double() - rew_r.double()).abs().max())
        assert err < REWARD_TOL, f"{where}: reward differs by {err:.2e}"
        assert torch.equal(term_g, term_r) and torch.equal(trunc_g, trunc_r), where
        if k == 5:  # partial reset with chosen starts; the other envs go on untouched
            mask = torch.tensor([False, True, False, True])
            chosen = dict(clip_index=[7, 2], frame_index=[0, 30], ref_mask=[True, False])
            _compare_obs(ref.reset(mask, **chosen), got.reset(mask, **chosen), f"partial reset after {where}")
            _compare_physics(ref, got, f"partial reset after {where}")
            assert got.clip.tolist() == [CLIPS[0], 7, CLIPS[2], 2]


def test_env_specs_on_warp(library):
    env = HumanoidMimicEnv(num_envs=2, motion_library=library, nthread=1, seed=0, backend="warp", device="cpu")
    check_env_specs(env)
    td = env.rollout(3)
    assert td["next", "reward"].dtype == torch.float32 and torch.isfinite(td["next", "reward"]).all()


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error where no GPU is visible")
def test_warp_on_cuda_without_gpu_is_a_clear_error(library):
    with pytest.raises(ValueError, match="no CUDA GPU.*device='cpu'"):
        HumanoidMimicEnv(num_envs=2, motion_library=library, backend="warp", device="cuda")
