"""Repository-level pytest settings: modules whose optional dependency is missing are not collected."""
import importlib.util

# The "warp" physics backend imports MuJoCo Warp at module level (extra "gpu"); its tests skip on their own.
collect_ignore = [] if importlib.util.find_spec("mujoco_warp") else ["torchrl_mmppo/envs/physics/warp.py"]
