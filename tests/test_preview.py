"""preview.png: the points drawn from behind the cloud with a z-buffer, each pixel showing
its nearest point (the first of equal depths) whatever order the points come in."""

import cv2
import numpy as np

from rvggt_jax.app.exports import preview_png_bytes


def _draw(xyz, rgb):
    c2w = np.eye(4)[None]  # one camera, at the origin: behind the eye, so no dot
    png = preview_png_bytes(np.asarray(xyz, np.float64), np.asarray(rgb, np.uint8), c2w, np.eye(3)[None], (4, 4))
    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]  # RGB


def test_each_pixel_shows_its_nearest_point_in_either_order():
    # Median (0, 0, 2), extent 1: the eye at the origin, both points on its axis (the
    # image's centre), the red one nearer. A third point off the axis draws elsewhere.
    near, far, aside = [0.0, 0.0, 1.0], [0.0, 0.0, 3.0], [0.5, 0.0, 2.0]
    red, blue, green = [255, 0, 0], [0, 0, 255], [0, 255, 0]
    for xyz, rgb in [([near, far, aside], [red, blue, green]), ([far, aside, near], [blue, green, red])]:
        img = _draw(xyz, rgb)
        h, w = img.shape[:2]
        assert img[h // 2, w // 2].tolist() == red
        u = int(0.9 * w * 0.5 / 2.0 + w / 2)
        assert img[h // 2, u].tolist() == green
        assert (img == 255).all(-1).sum() == h * w - 2  # the rest is the white background


def test_equal_depths_draw_the_first_point():
    # Three points at one place (extent 0, taken as 1: the eye 2 behind them, on their
    # axis): the first of the equal depths wins, in either order.
    here, red, blue = [0.0, 0.0, 2.0], [255, 0, 0], [0, 0, 255]
    for rgb in ([red, blue, blue], [blue, red, red]):
        img = _draw([here] * 3, rgb)
        h, w = img.shape[:2]
        assert img[h // 2, w // 2].tolist() == rgb[0]
        assert (img == 255).all(-1).sum() == h * w - 1
