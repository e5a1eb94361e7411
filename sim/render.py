"""Offscreen rendering of the head: frames from the scene cameras, labelled side-by-side tiles.

Headless by default: the GL backend is chosen by :mod:`headsync.sim` when the package is imported
(EGL, else OSMesa). The scene sets a 1024 shadow map and no MSAA, which keeps 640 x 480 well
above real time on a CPU renderer.
"""

from __future__ import annotations

import logging

import mujoco  # isort: skip  (after headsync.sim, the parent package, chose the GL backend)
import numpy as np

from headsync import sim
from headsync.core.errors import RuntimeFailure

log = logging.getLogger(__name__)
CAMERAS = ("front", "three_quarter")
LABEL_HEIGHT = 28


class HeadRenderer:
    """Render one model's head from a named camera into RGB arrays.

    Args:
        model: the compiled scene (``sim.head_model.load_model``).
        width: image width, pixels.
        height: image height, pixels.
        camera: scene camera name (:data:`CAMERAS`).

    Raises:
        RuntimeFailure: no offscreen GL context could be created (names the backend).
    """

    def __init__(self, model: mujoco.MjModel, width: int = 640, height: int = 480,
                 camera: str = "three_quarter") -> None:
        if camera not in CAMERAS:
            raise ValueError(f"unknown camera {camera!r}; choose from {', '.join(CAMERAS)}")
        if width < 16 or height < 16 or width > 4096 or height > 4096:
            raise ValueError(f"image size {width}x{height} outside 16..4096 pixels")
        # The offscreen buffer is sized to the image: a software renderer pays for every
        # pixel of the buffer, so a larger one than needed costs frame rate.
        model.vis.global_.offwidth = width
        model.vis.global_.offheight = height
        self.model = model
        self.camera = camera
        self.data = mujoco.MjData(model)
        try:
            self._renderer = mujoco.Renderer(model, height=height, width=width)
        except Exception as exc:  # mujoco raises plain Exceptions from the GL layer
            raise RuntimeFailure(
                f"cannot create an offscreen GL context with MUJOCO_GL={sim.GL_BACKEND!r}: "
                f"{exc} (install libegl1 or libosmesa6; `make setup` does)") from exc

    def render_pose(self, qpos: np.ndarray) -> np.ndarray:
        """The image (height, width, 3) uint8 of the head at joint angles ``qpos``."""
        self.data.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        self._renderer.update_scene(self.data, camera=self.camera)
        return self._renderer.render()

    def close(self) -> None:
        """Free the GL context."""
        self._renderer.close()

    def __enter__(self) -> HeadRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def add_label(image: np.ndarray, text: str) -> np.ndarray:
    """The image with a dark strip and ``text`` written at its top (PIL's default font)."""
    from PIL import Image, ImageDraw, ImageFont

    img = Image.fromarray(image)
    draw = ImageDraw.Draw(img)
    draw.rectangle([0, 0, img.width, LABEL_HEIGHT], fill=(15, 18, 24))
    try:
        font = ImageFont.load_default(size=18)
    except TypeError:  # Pillow < 10.1 has a fixed-size default font
        font = ImageFont.load_default()
    draw.text((10, 4), text, fill=(235, 235, 235), font=font)
    return np.asarray(img)


def tile(images: list[np.ndarray], labels: list[str] | None = None) -> np.ndarray:
    """Images side by side (same size), each labelled when ``labels`` is given."""
    if labels is not None:
        images = [add_label(im, lab) for im, lab in zip(images, labels, strict=True)]
    return np.hstack(images) if len(images) > 1 else images[0]
