import sys

import imageio.v3 as iio
import numpy as np
import pytest

from torchrl_mmppo.envs.render import gl_backend_error, render_filmstrip, render_frames, render_video

_GL_ERROR = gl_backend_error()
needs_gl = pytest.mark.skipif(_GL_ERROR is not None, reason=f"cannot render here: {_GL_ERROR}")


@pytest.fixture(scope="module")
def clip_qpos(library):
    """qpos [T, 63] of the first 12 frames of clip 0 (root pos, quat, joints)."""
    s = int(library.starts[0])
    f = library.fields
    return np.concatenate([f[k][s:s + 12].double().numpy() for k in ("position", "quaternion", "joints")], axis=1)


@needs_gl
def test_render_frames_agent_and_ghost(clip_qpos):
    both = render_frames(clip_qpos[:2], clip_qpos[:2], width=64, height=48)
    alone = render_frames(clip_qpos[:2], None, width=64, height=48)
    assert both.shape == alone.shape == (2, 48, 64, 3) and both.dtype == np.uint8
    assert alone.std() > 5  # a scene, not a blank image
    assert np.abs(both.astype(int) - alone.astype(int)).sum() > 0  # the ghost is drawn
    overlaid = render_frames(clip_qpos[:1], clip_qpos[:1], width=64, height=48, ghost_offset=(0, 0, 0))
    assert not np.array_equal(overlaid[0], both[0])


@needs_gl
def test_filmstrip_png(clip_qpos, tmp_path):
    path = tmp_path / "strip.png"
    strip = render_filmstrip(clip_qpos, clip_qpos, path, n_frames=4, width=64, height=48)
    assert strip.shape == (48, 4 * 64, 3)
    np.testing.assert_array_equal(iio.imread(path)[..., :3], strip)


@needs_gl
def test_video_gif(clip_qpos, tmp_path):
    path = render_video(clip_qpos[:3], clip_qpos[:3], tmp_path / "clip.gif", width=64, height=48)
    assert iio.imread(path).shape[0] == 3


def test_mp4_without_ffmpeg_says_how_to_install(clip_qpos, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)
    with pytest.raises(ImportError, match="pip install imageio-ffmpeg"):
        render_video(clip_qpos, None, tmp_path / "clip.mp4")
    with pytest.raises(ValueError, match=".mp4 or .gif"):
        render_video(clip_qpos, None, tmp_path / "clip.avi")


def test_bad_qpos_raise(clip_qpos):
    with pytest.raises(ValueError, match=r"qpos_agent_seq must be \[T, 63\]"):
        render_frames(np.zeros((2, 62)))
    with pytest.raises(ValueError, match="frames"):
        render_frames(clip_qpos[:2], clip_qpos[:3])
    bad = clip_qpos[:1].copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        render_frames(bad)


@needs_gl
def test_filmstrip_frames_are_labelled_with_time_clip_and_figures(clip_qpos, tmp_path):
    plain = render_filmstrip(clip_qpos, clip_qpos, tmp_path / "a.png", n_frames=3)
    labelled = render_filmstrip(clip_qpos, clip_qpos, tmp_path / "b.png", n_frames=3, dt=0.03, label="CMU_016_22")
    assert plain.shape == labelled.shape == (240, 3 * 320, 3)
    corner = (slice(0, 30), slice(0, 90))
    for k in range(3):
        frame = np.s_[:, k * 320:(k + 1) * 320]
        a, b = plain[frame], labelled[frame]
        assert np.abs(a[corner].astype(int) - b[corner].astype(int)).sum() > 0  # the time / clip box
    with pytest.raises(ValueError, match="dt must be > 0"):
        render_filmstrip(clip_qpos, clip_qpos, tmp_path / "c.png", dt=0.0)


@needs_gl
def test_figure_marks_sit_on_the_figures(clip_qpos):
    """The projection that places the "agent" / "reference" marks lands on each figure's root in the image:
    the agent is drawn orange (red well above blue), the ghost grey (red = blue), the floor dark blue."""
    import mujoco

    from torchrl_mmppo.envs.render import _project, _render

    frames, heads = _render(clip_qpos[:1], clip_qpos[:1], width=320, height=240, ghost_offset=(1.0, 0.0, 0.0),
                            distance=4.0, azimuth=90.0, elevation=-12.0)
    root = clip_qpos[0, :3]
    cam = mujoco.MjvCamera()
    cam.distance, cam.azimuth, cam.elevation = 4.0, 90.0, -12.0
    lookat = root + np.array([0.5, 0.0, 0.0])  # the camera looks at the midpoint of the two roots
    (x, y), (gx, gy) = (_project(p, lookat, cam, 45.0, 320, 240) for p in (root, root + np.array([1.0, 0.0, 0.0])))
    r, g, b = frames[0, int(y), int(x)].astype(int)
    assert r - b > 60, (r, g, b)  # on the orange agent
    r, g, b = frames[0, int(gy), int(gx)].astype(int)
    assert abs(r - b) < 15 and r > 80, (r, g, b)  # on the grey ghost
    r, g, b = frames[0, int(y), int(x) + 30].astype(int)
    assert b > r, (r, g, b)  # between them: the floor
    (ax, ay), (hx, hy) = heads[0]
    assert abs(ax - x) < 3 and abs(hx - gx) < 3 and ay < y - 30 and hy < gy - 30  # marks above each figure
