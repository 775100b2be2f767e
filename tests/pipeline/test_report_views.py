"""The report's picture of the mesh as a photo's camera saw it: the right pixels, the right colours."""
import numpy as np
import open3d as o3d

from pipeline.report_html import render_mesh_from_camera


def _box(offset=np.zeros(3), side=2.2):
    m = o3d.geometry.TriangleMesh.create_box(side, side, side)
    v = np.asarray(m.vertices) - side / 2 + offset
    return v, np.asarray(m.triangles)


def test_a_box_seen_from_a_camera_covers_its_projection_in_its_colours():
    """A 2.2-unit cube 5 units in front of a camera with f = 200 px: its front face (3.9 units away)
    projects onto exactly the pixels whose centres lie in 100 +- 56.4; those take the vertex colours
    (blue on the left, red on the right, interpolated across the face), the rest is white. The same
    far from the origin (millions of units away), where float32 casting from the origin would blur it."""
    K = np.array([[200.0, 0, 100], [0, 200.0, 100], [0, 0, 1]])
    for offset in (np.zeros(3), np.array([3.3e6 + 0.37, -2.1e6 + 0.61, 4.7e6 + 0.29])):
        v, f = _box(offset)
        colours = np.where((v[:, 0] - offset[0] > 0)[:, None], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0])
        c2w = np.eye(4)
        c2w[:3, 3] = offset + [0, 0, -5.0]
        img = render_mesh_from_camera(v, f, colours, c2w, K, 200, 200).astype(np.int64)  # BGR
        assert img.shape == (200, 200, 3)
        hit = (img != 255).any(-1)
        jj = np.arange(200) + 0.5
        inside = np.abs(jj - 100) <= 200 * 1.1 / 3.9
        want = inside[:, None] & inside[None, :]
        assert (hit == want).all(), (hit.sum(), want.sum())
        face = img[want].reshape(112, 112, 3)
        assert (face[..., 1] == 0).all()  # no green anywhere in a red-blue face
        assert face[:, :10, 0].mean() > 200 and face[:, :10, 2].mean() < 40  # left edge blue (B channel first)
        assert face[:, -10:, 2].mean() > 200 and face[:, -10:, 0].mean() < 40  # right edge red
        mid = face[:, 51:61]
        assert abs(mid[..., 0].mean() - mid[..., 2].mean()) < 30  # halfway between


def test_a_camera_that_sees_nothing_gives_a_white_picture_at_the_reduced_size():
    v, f = _box()
    c2w = np.eye(4)
    c2w[:3, 3] = [0, 0, 5.0]  # behind the camera: it looks away from the box
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    img = render_mesh_from_camera(v, f, None, c2w, K, 640, 480, max_side=320)
    assert img.shape == (240, 320, 3) and (img == 255).all()
