"""Off-screen rendering of the agent beside a translucent ghost of its reference (``mujoco.Renderer``).

Poses are qpos vectors of :func:`~torchrl_mmppo.envs.walker.build_walker_model` (63 entries: root
position 3, root quaternion 4, the 56 joints in mocap order); both walkers are drawn in
:func:`~torchrl_mmppo.envs.walker.build_render_model`, the ghost shifted by ``ghost_offset`` (metres,
world frame; ``(0, 0, 0)`` overlays them). The camera tracks the midpoint of the two roots.

On a machine without a display, MuJoCo needs ``MUJOCO_GL=osmesa`` (package ``libosmesa6``) or
``MUJOCO_GL=egl`` in the environment BEFORE mujoco is first imported; this module sets
``MUJOCO_GL=osmesa`` as a default when no display is present and mujoco is not imported yet.
:func:`gl_backend_error` says why rendering is unavailable (tests skip with that reason).
"""
from __future__ import annotations

import os
from collections.abc import Sequence

from torchrl_mmppo._gl import default_headless_gl

default_headless_gl()

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from torchrl_mmppo.envs.walker import build_render_model, build_walker_model  # noqa: E402

__all__ = ["render_frames", "render_filmstrip", "render_video", "gl_backend_error"]

_HIDDEN = np.array([0.0, 0.0, -50.0])  # where the ghost goes when there is no reference


def gl_backend_error(width: int = 64, height: int = 48) -> str | None:
    """``None`` if an off-screen GL context works here, else a message saying why not and what to do."""
    try:
        renderer = mujoco.Renderer(build_walker_model().model, height, width)
    except Exception as err:  # noqa: BLE001 - any backend failure means "cannot render"
        backend = os.environ.get("MUJOCO_GL", "<unset: glfw>")
        return (f"no working OpenGL backend (MUJOCO_GL={backend}): {type(err).__name__}: {err}. "
                "Headless: `apt-get install libosmesa6` and set MUJOCO_GL=osmesa (or egl) before importing mujoco.")
    renderer.close()
    return None


def _as_seq(qpos, name: str, nq: int) -> np.ndarray:
    q = np.asarray(qpos, dtype=np.float64)
    if q.ndim == 1:
        q = q[None]
    if q.ndim != 2 or q.shape[1] != nq:
        raise ValueError(f"{name} must be [T, {nq}] qpos of build_walker_model(), got shape {q.shape}")
    if not np.isfinite(q).all():
        raise ValueError(f"{name} holds non-finite values")
    return q


def render_frames(
    qpos_agent_seq,
    qpos_ref_seq=None,
    *,
    width: int = 320,
    height: int = 240,
    ghost_offset=(1.0, 0.0, 0.0),
    distance: float = 4.0,
    azimuth: float = 90.0,
    elevation: float = -12.0,
) -> np.ndarray:
    """Images ``uint8 [T, height, width, 3]`` of the agent (and the reference ghost, if given) at each step."""
    return _render(qpos_agent_seq, qpos_ref_seq, width=width, height=height, ghost_offset=ghost_offset,
                   distance=distance, azimuth=azimuth, elevation=elevation)[0]


def _project(point: np.ndarray, lookat: np.ndarray, camera, fovy_deg: float, width: int, height: int) -> tuple[float, float]:
    """Pixel (x, y) of a world point seen by MuJoCo's free camera (``mjv_updateCamera``'s frame)."""
    az, el = np.deg2rad(camera.azimuth), np.deg2rad(camera.elevation)
    forward = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    up = np.array([-np.sin(el) * np.cos(az), -np.sin(el) * np.sin(az), np.cos(el)])
    right = np.cross(forward, up)
    rel = point - (lookat - camera.distance * forward)
    depth = max(float(rel @ forward), 1e-6)
    focal = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2)
    return 0.5 * width + focal * float(rel @ right) / depth, 0.5 * height - focal * float(rel @ up) / depth


def _render(qpos_agent_seq, qpos_ref_seq, *, width, height, ghost_offset, distance, azimuth, elevation):
    """``(frames, heads)``: the images and, per frame, the pixel positions of the agent's and the ghost's
    label anchors (0.8 m above each root; the ghost's is None without a reference)."""
    single = build_walker_model()
    agent = _as_seq(qpos_agent_seq, "qpos_agent_seq", single.model.nq)
    ref = None if qpos_ref_seq is None else _as_seq(qpos_ref_seq, "qpos_ref_seq", single.model.nq)
    if ref is not None and len(ref) != len(agent):
        raise ValueError(f"qpos_agent_seq has {len(agent)} frames but qpos_ref_seq has {len(ref)}")
    rm = build_render_model()
    offset = np.asarray(ghost_offset, dtype=np.float64)
    src = np.concatenate([single.root_qposadr, single.joint_qposadr])
    dst_agent = np.concatenate([rm.agent.root_qposadr, rm.agent.joint_qposadr])
    dst_ghost = np.concatenate([rm.ghost.root_qposadr, rm.ghost.joint_qposadr])
    data = mujoco.MjData(rm.model)
    camera = mujoco.MjvCamera()
    camera.distance, camera.azimuth, camera.elevation = distance, azimuth, elevation
    fovy = float(rm.model.vis.global_.fovy)
    above = np.array([0.0, 0.0, 0.8])
    frames = np.empty((len(agent), height, width, 3), dtype=np.uint8)
    heads = []
    try:
        renderer = mujoco.Renderer(rm.model, height, width)
    except Exception as err:  # noqa: BLE001
        raise RuntimeError(gl_backend_error(width, height) or str(err)) from err
    try:
        for i, q in enumerate(agent):
            data.qpos[dst_agent] = q[src]
            if ref is None:
                data.qpos[dst_ghost] = q[src]
                data.qpos[rm.ghost.root_qposadr[:3]] = _HIDDEN
            else:
                data.qpos[dst_ghost] = ref[i][src]
                data.qpos[rm.ghost.root_qposadr[:3]] += offset
            mujoco.mj_kinematics(rm.model, data)
            roots = [data.xpos[rm.agent.root_body_id].copy()]
            if ref is not None:
                roots.append(data.xpos[rm.ghost.root_body_id].copy())
            camera.lookat[:] = np.mean(roots, axis=0)
            renderer.update_scene(data, camera)
            frames[i] = renderer.render()
            pix = [_project(r + above, camera.lookat.copy(), camera, fovy, width, height) for r in roots]
            heads.append((pix[0], pix[1] if ref is not None else None))
    finally:
        renderer.close()
    return frames, heads


def _label(frame: np.ndarray, lines: Sequence[str], marks: Sequence[tuple[str, tuple[float, float] | None]]) -> np.ndarray:
    """``frame`` with ``lines`` in its top-left corner and each ``(text, (x, y))`` mark centred there."""
    from PIL import Image, ImageDraw, ImageFont

    img = Image.fromarray(frame)
    draw = ImageDraw.Draw(img)
    size = max(9, frame.shape[0] // 20)
    font = ImageFont.load_default(size=size)
    y = 2
    for line in lines:
        box = draw.textbbox((3, y), line, font=font)
        draw.rectangle((box[0] - 2, box[1] - 1, box[2] + 2, box[3] + 1), fill=(255, 255, 255))
        draw.text((3, y), line, fill=(0, 0, 0), font=font)
        y = box[3] + 3
    for text, xy in marks:
        if xy is None:
            continue
        box = draw.textbbox((0, 0), text, font=font)
        w, h = box[2] - box[0], box[3] - box[1]
        x0 = min(max(xy[0] - w / 2, 1), frame.shape[1] - w - 1)
        y0 = min(max(xy[1] - h, y), frame.shape[0] - h - 1)
        draw.rectangle((x0 - 2, y0 - 1, x0 + w + 2, y0 + h + 3), fill=(255, 255, 224), outline=(90, 90, 90))
        draw.text((x0, y0 - box[1]), text, fill=(0, 0, 0), font=font)
    return np.asarray(img)


def render_filmstrip(qpos_agent_seq, qpos_ref_seq, path, n_frames: int = 6, *, dt: float | None = None,
                     label: str | None = None, **render_kwargs) -> np.ndarray:
    """A PNG film strip of ``n_frames`` evenly spaced steps side by side; returns the image ``[H, n*W, 3]``.

    Each frame is labelled with its time (``t = step * dt``, when ``dt`` is given) and ``label``
    (e.g. the clip id), and the two figures are marked "agent" and "reference" (the translucent ghost).

    Example:
        >>> import numpy as np, tempfile, os
        >>> q = np.zeros((10, 63)); q[:, 2] = 1.2; q[:, 3:7] = [0.859, 1.0, 1.0, 0.859]
        >>> strip = render_filmstrip(q, q, os.path.join(tempfile.mkdtemp(), "strip.png"), n_frames=3,
        ...                          dt=0.03, label="CMU_016_22", width=64, height=48)  # doctest: +SKIP
        >>> strip.shape  # doctest: +SKIP
        (48, 192, 3)
    """
    import imageio.v3 as iio

    agent = np.asarray(qpos_agent_seq)
    steps = agent.shape[0] if agent.ndim == 2 else 1
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    if dt is not None and not dt > 0:
        raise ValueError(f"dt must be > 0 (seconds per recorded step), got {dt}")
    idx = np.unique(np.linspace(0, steps - 1, min(n_frames, steps)).round().astype(int))
    ref = None if qpos_ref_seq is None else np.asarray(qpos_ref_seq)
    if ref is not None and ref.shape[:1] != agent.shape[:1]:
        raise ValueError(f"qpos_agent_seq has {agent.shape[:1]} frames but qpos_ref_seq has {ref.shape[:1]}")
    kwargs = dict(width=320, height=240, ghost_offset=(1.0, 0.0, 0.0), distance=4.0, azimuth=90.0, elevation=-12.0)
    kwargs.update(render_kwargs)
    frames, heads = _render(agent.reshape(steps, -1)[idx], None if ref is None else ref.reshape(steps, -1)[idx], **kwargs)
    labelled = []
    for frame, i, (agent_xy, ghost_xy) in zip(frames, idx, heads):
        lines = ([f"t = {i * dt:.2f} s"] if dt is not None else [f"step {i}"]) + ([label] if label else [])
        labelled.append(_label(frame, lines, [("agent", agent_xy), ("reference", ghost_xy)]))
    strip = np.concatenate(labelled, axis=1)
    iio.imwrite(os.fspath(path), strip)
    return strip


def render_video(qpos_agent_seq, qpos_ref_seq, path, fps: float = 1 / 0.03, **render_kwargs) -> str:
    """Write an MP4 (through ``imageio-ffmpeg``, a dependency) or a GIF (``.gif``); returns the path."""
    import imageio.v3 as iio

    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".mp4", ".gif"):
        raise ValueError(f"render_video writes .mp4 or .gif, got {path!r}")
    if ext == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError as err:
            raise ImportError("writing MP4 needs imageio-ffmpeg (a dependency of torchrl-mmppo): "
                              "`pip install imageio-ffmpeg`, or pass a .gif path") from err
    frames = render_frames(qpos_agent_seq, qpos_ref_seq, **render_kwargs)
    if ext == ".mp4":
        iio.imwrite(path, frames, fps=fps, codec="libx264", macro_block_size=1)
    else:
        iio.imwrite(path, frames, duration=1000.0 / fps, loop=0)
    return path
