import gtsam
import numpy as np
import pytest

from scenecode_graph.errors import DataError
from scenecode_graph.geometry import (PinholeCamera, bilinear, downsample2, image_pyramid,
                                      look_at, pose_from_matrix, pose_from_tum, pose_to_tum,
                                      relative_pose, transform_points)


def test_project_backproject_roundtrip():
    cam = PinholeCamera.from_fov(64, 48, 60)
    rng = np.random.default_rng(0)
    uv = rng.uniform([0, 0], [63, 47], size=(100, 2))
    d = rng.uniform(0.5, 5, 100)
    p = cam.backproject(uv, d)
    uv2, z = cam.project(p)
    np.testing.assert_allclose(uv2, uv, atol=1e-10)
    np.testing.assert_allclose(z, d)


def test_resize_and_pyramid_keep_rays_consistent():
    cam = PinholeCamera(100.0, 110.0, 63.5, 47.5, 128, 96)
    # pixel (u, v) at level 0 corresponds to ((u + 0.5)/2 - 0.5, ...) at level 1
    c1 = cam.level(1)
    assert (c1.width, c1.height) == (64, 48)
    point = np.array([0.3, -0.2, 2.0])
    uv0, _ = cam.project(point)
    uv1, _ = c1.project(point)
    np.testing.assert_allclose(uv1, (uv0 + 0.5) / 2 - 0.5, atol=1e-12)
    # block averaging of a linear ramp equals sampling the ramp at the level-1 pixel centres
    u, v = cam.pixel_grid()
    ramp = 2 * u + 3 * v
    u1, v1 = c1.pixel_grid()
    np.testing.assert_allclose(downsample2(ramp), 2 * (2 * u1 + 0.5) + 3 * (2 * v1 + 0.5))
    assert [p.shape for p in image_pyramid(ramp, 3)] == [(96, 128), (48, 64), (24, 32)]


def test_frame_resize_keeps_depth_and_labels_under_the_pixel_centres():
    """Shrinking by 3: each output pixel takes the source pixel under its centre (source
    column 3 u + 1), where the resized camera's rays pass, not floor(3 u) one pixel aside."""
    from scenecode_graph.data.frame import Frame
    cam = PinholeCamera(30.0, 30.0, 5.5, 2.5, 12, 6)
    u, v = cam.pixel_grid()
    frame = Frame(rgb=np.zeros((6, 12, 3), np.float32), camera=cam,
                  depth=(1.0 + u + 10 * v).astype(np.float32), labels=(u + 1).astype(np.uint8))
    small = frame.resized(4, 2)
    u1, v1 = small.camera.pixel_grid()
    src_u, src_v = 3 * u1 + 1, 3 * v1 + 1  # the source pixel centre under each new centre
    np.testing.assert_array_equal(small.labels, src_u + 1)
    np.testing.assert_array_equal(small.depth, 1.0 + src_u + 10 * src_v)
    # and the resized camera sees that source pixel's ray there
    rays, rays1 = cam.rays(), small.camera.rays()
    np.testing.assert_allclose(rays1, rays[src_v.astype(int), src_u.astype(int)], atol=1e-12)


def test_crop_shifts_principal_point():
    cam = PinholeCamera(500.0, 500.0, 320.0, 240.0, 640, 480)
    c = cam.cropped(40, 45, 560, 425)
    assert (c.cx, c.cy, c.width, c.height) == (280.0, 195.0, 560, 425)
    with pytest.raises(DataError):
        cam.cropped(100, 0, 600, 480)


def test_relative_pose_maps_a_into_b():
    rng = np.random.default_rng(1)
    Ta = gtsam.Pose3.Expmap(rng.normal(size=6))
    Tb = gtsam.Pose3.Expmap(rng.normal(size=6))
    pa = rng.normal(size=(5, 3))
    world = transform_points(Ta, pa)
    pb = transform_points(Tb.inverse(), world)
    np.testing.assert_allclose(transform_points(relative_pose(Ta, Tb), pa), pb, atol=1e-12)


def test_bilinear_derivatives_match_finite_differences():
    rng = np.random.default_rng(2)
    img = rng.normal(size=(10, 12))
    uv = rng.uniform([0.2, 0.2], [10.7, 8.7], size=(30, 2))
    val, du, dv = bilinear(img, uv)
    h = 1e-6
    np.testing.assert_allclose(du, (bilinear(img, uv + [h, 0])[0] - bilinear(img, uv - [h, 0])[0])
                               / (2 * h), atol=1e-6)
    np.testing.assert_allclose(dv, (bilinear(img, uv + [0, h])[0] - bilinear(img, uv - [0, h])[0])
                               / (2 * h), atol=1e-6)
    # exact at pixel centres
    ij = np.array([[3.0, 4.0]])
    assert bilinear(img, ij)[0][0] == pytest.approx(img[4, 3])


def test_pose_parsing_refuses_bad_rotation():
    M = np.eye(4)
    M[0, 0] = 1.5
    with pytest.raises(DataError, match="orthonormal"):
        pose_from_matrix(M, "poses.txt", 3)
    T = gtsam.Pose3(gtsam.Rot3.Ypr(0.1, 0.2, 0.3), np.array([1.0, 2, 3]))
    assert pose_from_tum(pose_to_tum(T)).equals(T, 1e-9)
    assert pose_from_matrix(T.matrix()).equals(T, 1e-9)


def test_look_at_points_optical_axis_at_target():
    T = look_at([1.0, 2.0, 1.5], [3.0, 2.0, 1.0])
    target_cam = transform_points(T.inverse(), np.array([3.0, 2.0, 1.0]))
    assert target_cam[2] > 0
    np.testing.assert_allclose(target_cam[:2], 0, atol=1e-12)


def test_correspondences_match_projection_and_occlusion():
    from scenecode_graph.geometry import correspondences
    cam = PinholeCamera.from_fov(32, 24, 60)
    depth_a = np.full((24, 32), 2.0)
    T_ba = gtsam.Pose3(gtsam.Rot3(), np.array([0.1, 0.0, 0.0]))  # B sees A's points shifted
    uv, z, valid = correspondences(cam, depth_a, T_ba, cam)
    np.testing.assert_allclose(z, 2.0)
    np.testing.assert_allclose(uv[..., 0] - cam.pixel_grid()[0], cam.fx * 0.1 / 2.0)
    assert valid[:, :20].all() and not valid[:, -1].any()
    # B sees a closer surface everywhere: every correspondence is occluded
    _, _, valid_occ = correspondences(cam, depth_a, T_ba, cam, depth_b=np.full((24, 32), 1.0))
    assert not valid_occ.any()


def test_block_median_depth_leaves_no_hole_at_an_edge():
    from scenecode_graph.geometry import downsample_depth, median_downsample_depth
    d = np.array([[1.0, 1.0, 2.0, 2.0],
                  [1.0, 5.0, 2.0, 0.0],   # an edge (1 | 5) and a hole (0) in the blocks
                  [0.0, 0.0, 3.0, 3.0],
                  [0.0, 0.0, 3.0, 4.0]])
    np.testing.assert_array_equal(median_downsample_depth(d, 1), [[1.0, 2.0], [0.0, 3.0]])
    np.testing.assert_array_equal(downsample_depth(d, 1), [[0.0, 0.0], [0.0, 0.0]])
    # two levels: one 4x4 block, its valid depths' median
    valid = d[d > 0]
    assert median_downsample_depth(d, 2)[0, 0] == np.median(valid)
    # on a smooth surface both agree to within the surface's slope over a block
    ramp = np.add.outer(np.linspace(2, 2.1, 8), np.linspace(0, 0.05, 8))
    np.testing.assert_allclose(median_downsample_depth(ramp, 2), downsample_depth(ramp, 2),
                               rtol=1e-12)
    with pytest.raises(DataError, match="4x4 blocks of a depth image of size 6x4"):
        median_downsample_depth(np.ones((4, 6)), 2)


def test_tum_pose_order_is_tx_ty_tz_qx_qy_qz_qw():
    T = gtsam.Pose3(gtsam.Rot3.Rz(0.5), np.array([1.0, 2.0, 3.0]))
    row = [1.0, 2.0, 3.0, 0.0, 0.0, np.sin(0.25), np.cos(0.25)]
    assert pose_from_tum(row).equals(T, 1e-12)
    np.testing.assert_allclose(pose_to_tum(T), row, atol=1e-12)
