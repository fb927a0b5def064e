"""Rollout videos: MP4, and a GIF when ffmpeg cannot be started (e.g. fork failing with ENOMEM)."""

from __future__ import annotations

import imageio.v2 as imageio
import numpy as np

import mtil.video as video


def frames(n=5):
    return [np.full((30, 40, 3), 20 * i, np.uint8) for i in range(n)]


def test_mp4_is_written(tmp_path):
    out = video.write_video(tmp_path / "a.mp4", frames())
    assert out == tmp_path / "a.mp4" and out.stat().st_size > 0
    back = [f for f in imageio.get_reader(out)]
    assert len(back) == 5 and min(back[0].shape[:2]) >= 256  # 30 x 40 enlarged 9x (then padded to 16s)


def test_gif_fallback_when_ffmpeg_cannot_start(tmp_path, monkeypatch):
    real = imageio.mimsave

    def no_fork(uri, ims, **kw):
        if str(uri).endswith(".mp4"):
            raise OSError(12, "Cannot allocate memory")
        return real(uri, ims, **kw)

    monkeypatch.setattr(video.imageio, "mimsave", no_fork)
    out = video.write_video(tmp_path / "a.mp4", frames())
    assert out == tmp_path / "a.gif" and not (tmp_path / "a.mp4").exists()
    back = imageio.mimread(out)
    assert len(back) == 5 and back[0].shape[:2] == (270, 360)  # enlarged 9x, pixels kept sharp
    assert not [p for p in tmp_path.iterdir() if ".tmp" in p.name]  # nothing half-written left behind
