"""DAgger-MMPPO as TorchRL components: losses, networks, transforms, a batched CMU humanoid env, a two-stage recipe."""
from torchrl_mmppo._gl import default_headless_gl

# Before anything imports mujoco or dm_control: on a headless machine with OSMesa, MuJoCo renders
# off-screen and dm_control does not try (and warn about) glfw's missing X11 DISPLAY.
default_headless_gl()
