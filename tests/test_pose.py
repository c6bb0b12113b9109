"""Pose-encoding helpers against values known by construction."""

import numpy as np

from rvggt_jax.pose import camera_to_world, extrinsics, intrinsics, quat_to_mat


def _quat_xyzw(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.concatenate([axis * np.sin(angle / 2), [np.cos(angle / 2)]])


def test_rotation_about_z():
    rot = np.asarray(quat_to_mat(_quat_xyzw([0, 0, 1], np.pi / 2)))
    np.testing.assert_allclose(rot, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-6)
    # Non-unit quaternions give the same rotation (the official code divides by |q|^2).
    np.testing.assert_allclose(np.asarray(quat_to_mat(3 * _quat_xyzw([0, 0, 1], np.pi / 2))), rot, atol=1e-6)


def test_extrinsics_intrinsics_and_camera_centre():
    t = np.array([1.0, -2.0, 0.5])
    q = _quat_xyzw([1, 1, 0], 0.3)
    fov_h, fov_w = 2 * np.arctan(196 / 300.0), 2 * np.arctan(259 / 310.0)
    enc = np.concatenate([t, q, [fov_h, fov_w]]).astype(np.float32)
    w2c = np.asarray(extrinsics(enc))
    assert w2c.shape == (3, 4)
    np.testing.assert_allclose(w2c[:, 3], t, atol=1e-6)
    k = np.asarray(intrinsics(enc, (392, 518)))
    np.testing.assert_allclose(k, [[310, 0, 259], [0, 300, 196], [0, 0, 1]], rtol=1e-5)
    c2w = np.asarray(camera_to_world(w2c))
    centre = c2w[:, 3]
    np.testing.assert_allclose(w2c[:, :3] @ centre + t, 0, atol=1e-5)  # the centre maps to the origin


def test_given_intrinsics_follow_a_mixed_size_frame_through_its_resize_to_the_streams_size():
    """A 70x70 frame in a stream of 70x56 frames is preprocessed to 70x70, then resized to
    70x56 (FileSource conforms mixed sizes): its K's rows scale by 56/70, so a centred
    principal point stays centred and the vertical focal length shrinks with the height."""
    from rvggt_jax.pose import intrinsics_after_preprocess

    k = intrinsics_after_preprocess((50.0, 50.0, 34.5, 34.5), (70, 70), (56, 70))
    np.testing.assert_allclose(k, [[50.0, 0, 34.5], [0, 40.0, 27.5], [0, 0, 1]], rtol=1e-12)
    same = intrinsics_after_preprocess((50.0, 50.0, 34.5, 27.5), (56, 70), (56, 70))  # no resize: as given
    np.testing.assert_array_equal(same, [[50.0, 0, 34.5], [0, 50.0, 27.5], [0, 0, 1]])
