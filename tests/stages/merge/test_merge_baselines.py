"""Merge baselines (append + voxel, range filter, TSDF) and the accuracy evaluation against the truth."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from cellscan.recordings.geometry import scoring, surface
from cellscan.recordings.sim.choices import PresetName
from cellscan.recordings.sim.depth_camera import DepthNoiseModel, SimulatedDepthCamera
from cellscan.recordings.sim.scan import d415_intrinsics
from cellscan.stages.merge.baselines import (
    BaselineSettings,
    VoxelAccumulator,
    append_range,
    append_voxel,
    tsdf,
)
from cellscan.stages.merge.errors import MergeError
from cellscan.stages.merge.source import PosedFrame

PLANE_Z = 0.0011  # off the 2 mm voxel lattice, so the TSDF zero crossing never sits on a voxel sample
HEIGHT = 0.4  # camera above the plane: exact 1 mm depth counts when looking straight down
CAMERA = d415_intrinsics(96, 54)


def plane(z: float = PLANE_Z, half: float = 0.5) -> o3d.geometry.TriangleMesh:
    corners = [(-half, -half, z), (half, -half, z), (half, half, z), (-half, half, z)]
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.array(corners)),
        o3d.utility.Vector3iVector(np.array([[0, 1, 2], [0, 2, 3]])),
    )
    return mesh.compute_triangle_normals()


def looking_down(x: float = 0.0, y: float = 0.0, tilt_deg: float = 0.0, height: float = HEIGHT) -> np.ndarray:
    """Optical frame above the plane, z down, tilted about the base x axis."""
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("x", tilt_deg, degrees=True).as_matrix() @ np.diag([1.0, -1.0, -1.0])
    pose[:3, 3] = (x, y, PLANE_Z + height)
    return pose


def render(
    meshes: list[o3d.geometry.TriangleMesh],
    poses: list[np.ndarray],
    preset: PresetName = "exact",
    seed: int = 0,
) -> list[PosedFrame]:
    camera = SimulatedDepthCamera(meshes, CAMERA, DepthNoiseModel.preset(preset), seed=seed)
    frames = []
    for i, pose in enumerate(poses):
        frames.append(PosedFrame(i, i * 33_333_333, camera.capture(pose), 0.001, pose))  # mm counts
    return frames


def base_points(frames: list[PosedFrame]) -> np.ndarray:
    parts = [
        CAMERA.backproject(f.depth_m) @ f.base_T_camera[:3, :3].T + f.base_T_camera[:3, 3] for f in frames
    ]
    return np.concatenate(parts)


@pytest.fixture(scope="module")
def noisy_frames() -> list[PosedFrame]:
    poses = [looking_down(0.01 * i, -0.005 * i, tilt_deg=5.0 * i) for i in range(-2, 3)]
    return render([plane()], poses, preset="d415")


def test_append_voxel_equals_one_shot_downsample(noisy_frames: list[PosedFrame]) -> None:
    settings = BaselineSettings(merge_voxels=300)  # fold into the state many times
    merged = append_voxel(iter(noisy_frames), CAMERA, settings)
    everything = base_points(noisy_frames)
    one_shot = o3d.t.geometry.PointCloud(o3d.core.Tensor.from_numpy(everything)).voxel_down_sample(
        settings.voxel_m
    )
    reference = one_shot.point.positions.numpy()
    assert merged.frames == 5 and merged.normals is None
    assert len(merged.points) == len(reference) and merged.counts is not None
    assert merged.counts.sum() == len(everything)
    order = np.lexsort(np.floor(reference / settings.voxel_m).T[::-1])  # x, then y, then z: our key order
    # Open3D accumulates in float32 (micrometre rounding); ours sums in float64.
    np.testing.assert_allclose(merged.points, reference[order], atol=1e-6)
    keys = np.floor(everything / settings.voxel_m)
    for i in (0, len(merged.points) // 2, len(merged.points) - 1):
        members = everything[np.all(keys == np.floor(merged.points[i] / settings.voxel_m), axis=1)]
        assert len(members) == merged.counts[i]
        np.testing.assert_allclose(merged.points[i], members.mean(axis=0), atol=1e-12)


def test_fold_schedule_does_not_change_the_result(noisy_frames: list[PosedFrame]) -> None:
    often = append_voxel(iter(noisy_frames), CAMERA, BaselineSettings(merge_voxels=1))
    once = append_voxel(iter(noisy_frames), CAMERA, BaselineSettings())
    np.testing.assert_allclose(often.points, once.points, rtol=0, atol=1e-15)
    assert often.counts is not None and once.counts is not None
    np.testing.assert_array_equal(often.counts, once.counts)


def test_range_filter_drops_out_of_range_points() -> None:
    pose = looking_down(tilt_deg=35.0)  # depths from about 0.33 m to 0.62 m across the image
    (frame,) = render([plane()], [pose])
    settings = BaselineSettings()
    depth = frame.depth_m
    in_range = (depth >= settings.min_range_m) & (depth <= settings.max_range_m)
    assert 0 < in_range.sum() < (depth > 0).sum()
    everything = append_voxel([frame], CAMERA, settings)
    kept = append_range([frame], CAMERA, settings)
    assert everything.counts is not None and kept.counts is not None
    assert everything.counts.sum() == (depth > 0).sum()
    assert kept.counts.sum() == in_range.sum()
    # A voxel mean of in-range points is itself in range (z is linear in the point).
    z = ((kept.points - pose[:3, 3]) @ pose[:3, :3])[:, 2]
    assert z.min() >= settings.min_range_m - 1e-9 and z.max() <= settings.max_range_m + 1e-9


def test_bounding_box_drops_points_outside() -> None:
    frames = render([plane()], [looking_down()])
    settings = BaselineSettings(bbox_min=(0.0, -1.0, -1.0), bbox_max=(1.0, 1.0, 1.0))
    merged = append_voxel(frames, CAMERA, settings)
    everything = base_points(frames)
    assert merged.counts is not None and merged.counts.sum() == (everything[:, 0] >= 0).sum()
    assert merged.points[:, 0].min() >= 0.0


def test_tsdf_of_an_exact_plane_lies_on_it() -> None:
    poses = [looking_down(0.01 * i, 0.0, tilt_deg=8.0 * i) for i in (-1, 0, 1)]
    frames = render([plane()], poses)
    settings = BaselineSettings(tsdf_block_count=64)  # grows by rehashing: the estimate is no limit
    merged = tsdf(iter(frames), CAMERA, settings)
    assert merged.frames == 3 and len(merged.points) > 1000
    assert np.abs(merged.points[:, 2] - PLANE_Z).max() < settings.voxel_m
    assert np.abs(merged.points[:, 2] - PLANE_Z).mean() < 0.1 * settings.voxel_m
    assert merged.normals is not None and np.abs(merged.normals[:, 2]).min() > 0.95
    assert merged.counts is not None
    assert merged.counts.min() >= settings.tsdf_min_observations and merged.counts.max() == 3


def test_tsdf_follows_the_ros_pixel_convention() -> None:
    """Open3D reads pixel int(u); with the +0.5 shift the surface ends on the ROS pixel borders."""
    (frame,) = render([plane()], [looking_down()])
    depth = frame.depth.copy()
    depth[:, :48] = 0  # columns 48.. valid: in ROS coordinates the valid area starts at u = 47.5
    frame = dataclasses.replace(frame, depth=depth)
    merged = tsdf([frame], CAMERA, BaselineSettings(tsdf_min_observations=1))
    local = (merged.points - frame.base_T_camera[:3, 3]) @ frame.base_T_camera[:3, :3]
    u = CAMERA.fx * local[:, 0] / local[:, 2] + CAMERA.cx
    v = CAMERA.fy * local[:, 1] / local[:, 2] + CAMERA.cy
    step = 0.002 / (HEIGHT / CAMERA.fx)  # one voxel, in pixels
    assert 47.5 - 1e-3 <= u.min() < 47.5 + step
    assert CAMERA.width - 0.5 - step < u.max() <= CAMERA.width - 0.5 + 1e-3  # last column kept (padding)
    assert -0.5 - 1e-3 <= v.min() < -0.5 + step
    assert CAMERA.height - 0.5 - step < v.max() <= CAMERA.height - 0.5 + 1e-3


def test_tsdf_range_filter() -> None:
    pose = looking_down(tilt_deg=35.0)
    frames = render([plane()], [pose])
    settings = BaselineSettings(tsdf_min_observations=1)
    full = tsdf(frames, CAMERA, settings)
    ranged = tsdf(frames, CAMERA, settings, range_filter=True)
    assert 0 < len(ranged.points) < 0.8 * len(full.points)
    z = ((ranged.points - pose[:3, 3]) @ pose[:3, :3])[:, 2]
    assert (
        z.min() > settings.min_range_m - settings.voxel_m
        and z.max() < settings.max_range_m + settings.voxel_m
    )


def test_tsdf_rejects_distortion() -> None:
    camera = dataclasses.replace(CAMERA, distortion=(0.1, 0.0, 0.0, 0.0, 0.0))
    with pytest.raises(MergeError, match="undistorted"):
        tsdf([], camera, BaselineSettings())


def test_voxel_state_depends_on_voxels_not_frames() -> None:
    (frame,) = render([plane()], [looking_down()])
    points = base_points([frame])
    one, twenty = VoxelAccumulator(0.002, merge_voxels=2000), VoxelAccumulator(0.002, merge_voxels=2000)
    one.add(points)
    one.flush()
    per_entry = 8 + 24 + 8  # key, sums, count
    peak = 0
    for _ in range(20):
        twenty.add(points)
        peak = max(peak, twenty.nbytes)
    twenty.flush()
    assert twenty.voxels == one.voxels and twenty.nbytes == one.nbytes
    # Pending batches never exceed the fold threshold plus one batch.
    assert peak <= one.nbytes + (2000 + one.voxels) * per_entry
    p1, c1 = one.means()
    p20, c20 = twenty.means()
    np.testing.assert_allclose(p20, p1, atol=1e-12)
    np.testing.assert_array_equal(c20, 20 * c1)


def test_settings_are_checked() -> None:
    with pytest.raises(ValueError, match="range"):
        BaselineSettings(min_range_m=0.5, max_range_m=0.4)
    with pytest.raises(ValueError, match="both"):
        BaselineSettings(bbox_min=(0.0, 0.0, 0.0))
    assert BaselineSettings().trunc_m == pytest.approx(0.008)


def test_accuracy_on_and_off_the_mesh() -> None:
    box = o3d.geometry.TriangleMesh.create_box(0.2, 0.1, 0.05)
    box.translate((0.5, 0.2, 0.0))
    points, normals = surface.sample_surface(box, 5000, seed=1)
    on = scoring.accuracy(points, box)
    assert on["count"] == 5000 and on["max_m"] < 1e-6
    off = scoring.accuracy(points + 0.001 * normals, box)
    assert off["mean_m"] == pytest.approx(0.001, abs=1e-6)
    assert off["rms_m"] == pytest.approx(0.001, abs=1e-6) and off["p95_m"] == pytest.approx(0.001, abs=1e-6)
    signed = surface.signed_distances(points + 0.001 * normals, box)  # watertight: Open3D's parity test
    np.testing.assert_allclose(signed, 0.001, atol=1e-6)
    assert (surface.signed_distances(points - 0.001 * normals, box) < 0).all()
    assert math.isnan(scoring.accuracy(np.empty((0, 3)), box)["mean_m"])


def test_signed_distances_of_an_open_mesh_use_the_triangle_normal() -> None:
    points = np.array([[0.1, 0.2, PLANE_Z + 0.003], [0.0, -0.1, PLANE_Z - 0.002]])
    np.testing.assert_allclose(surface.signed_distances(points, plane()), [0.003, -0.002], atol=1e-6)


def test_coverage_of_full_and_half_clouds() -> None:
    mesh = plane(half=0.1)
    observable, _ = surface.sample_surface(mesh, 4000, seed=2)
    dense, _ = surface.sample_surface(mesh, 200_000, seed=3)  # 5 points per mm^2
    assert scoring.coverage(dense, observable) > 0.99
    assert scoring.coverage(dense[dense[:, 0] < 0], observable) == pytest.approx(0.5, abs=0.03)
    assert scoring.coverage(np.empty((0, 3)), observable) == 0.0
    assert scoring.coverage(dense + np.array([0.0, 0.0, 0.002]), observable) == 0.0  # everything 2 mm off


def test_observable_surface_respects_view_range_and_occlusion() -> None:
    table = plane()
    blocker = o3d.geometry.TriangleMesh.create_box(0.1, 0.1, 0.02)
    blocker.translate((-0.05, -0.05, 0.1))
    mesh = table + blocker
    pose = looking_down()
    seen = scoring.observable_surface(mesh, [pose], CAMERA, 0.25, 0.45, samples=40_000, stride=1)
    on_table = seen[np.abs(seen[:, 2] - PLANE_Z) < 1e-6]
    footprint = (CAMERA.width / CAMERA.fx * HEIGHT) * (CAMERA.height / CAMERA.fy * HEIGHT)
    table_share = 1.0 / (1.0 + 0.01 + 4 * 0.1 * 0.02 + 0.01)  # table area / total area
    expected = 40_000 * table_share * (footprint - 0.1 * 0.1 * (HEIGHT / (HEIGHT - 0.12)) ** 2)
    assert len(on_table) == pytest.approx(expected, rel=0.05)
    # Nothing is seen under the blocker, or in its shadow (cast from the camera above the origin).
    assert not np.any(np.all(np.abs(on_table[:, :2]) < 0.05, axis=1))
    assert np.any(np.abs(seen[:, 2] - 0.12) < 1e-6)  # its top is seen
    assert len(scoring.observable_surface(mesh, [pose], CAMERA, 0.41, 0.45, samples=10_000)) == 0


def test_accuracy_in_range_measures_only_the_observable_surface() -> None:
    # Points 1 mm off the plane inside the camera's footprint, 3 mm off it far outside: all points
    # give the mix, the observable ones only the footprint's 1 mm.
    mesh = surface.Surface(plane())
    inside = np.array([[0.0, 0.0, PLANE_Z + 0.001], [0.02, 0.01, PLANE_Z + 0.001]])
    outside = np.array([[0.4, 0.4, PLANE_Z + 0.003]])
    acc = scoring.accuracy_in_range(np.vstack([inside, outside]), mesh, [looking_down()], CAMERA, 0.25, 0.45)
    assert acc["count"] == 3 and acc["in_range_count"] == 2
    assert acc["in_range_share"] == pytest.approx(2 / 3)
    assert acc["in_range_mean_m"] == pytest.approx(0.001, abs=1e-9)
    assert acc["max_m"] == pytest.approx(0.003, abs=1e-9)
    empty = scoring.accuracy_in_range(np.empty((0, 3)), mesh, [looking_down()], CAMERA, 0.25, 0.45)
    assert empty["in_range_count"] == 0 and math.isnan(empty["in_range_share"])


def test_uncertainty_honesty_and_error_vs_n() -> None:
    err, bound = np.array([0.001, -0.002, 0.003, 0.0]), np.array([0.002, 0.002, 0.001, 0.0])
    assert scoring.uncertainty_honesty(err, bound) == 0.75  # |-0.002| <= 0.002 counts, so does 0 <= 0
    with pytest.raises(ValueError):
        scoring.uncertainty_honesty(err, bound[:2])
    rng = np.random.default_rng(0)
    n = rng.integers(1, 1001, size=20_000)
    true_error = rng.normal(0.0, 0.005, size=n.size) / np.sqrt(n)
    rows = scoring.error_vs_n(true_error, n, bins=6)
    assert sum(r[2] for r in rows) == n.size
    centres, medians = np.array([r[0] for r in rows]), np.array([r[1] for r in rows])
    slope = np.polyfit(np.log(centres), np.log(medians), 1)[0]
    assert slope == pytest.approx(-0.5, abs=0.1)
    assert scoring.error_vs_n(np.empty(0), np.empty(0)) == []


def test_no_frames_give_empty_clouds() -> None:
    settings = BaselineSettings(tsdf_block_count=16)
    for merged in (
        append_voxel([], CAMERA, settings),
        append_range([], CAMERA, settings),
        tsdf([], CAMERA, settings),
    ):
        assert merged.points.shape == (0, 3) and merged.frames == 0
