"""The comparison methods of the merge: the seed paper's baselines B1-B3 and Open3D TSDF fusion.

Every method is a plain function ``(frames, camera, settings) -> MergedCloud`` that consumes the posed
frames one at a time and keeps memory bounded by the size of the scene (voxels), never by the number of
frames, so it runs on a whole recording as well as on a live stream.

* :func:`append_voxel` (B1/B2 of Malhan et al. 2022, section 10): every frame's points, no range filter,
  appended and voxel down-sampled. The down-sampling is incremental (:class:`VoxelAccumulator`) and gives
  the same voxel means as appending everything and calling Open3D's tensor ``voxel_down_sample``, whose
  grid is anchored at the origin like ours (the legacy ``PointCloud.voxel_down_sample`` anchors its grid
  at the cloud's bounding box instead, so its voxels differ).
* :func:`append_range` (B3): the same, keeping only points whose z-depth lies in the acceptable range.
* :func:`tsdf`: Open3D ``VoxelBlockGrid`` TSDF integration (KinectFusion-style running average of the
  truncated signed distance), with or without the acceptable range.

B1 and B2 differ only in which frames they get (random versus set-cover imaging configurations): that is
the caller's choice of ``frames``, so one function serves both.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from cellscan.recordings.models.camera import CameraIntrinsics
from cellscan.stages.merge.errors import MergeError
from cellscan.stages.merge.keys import pack_cells, unpack_keys
from cellscan.stages.merge.source import PosedFrame

o3c = o3d.core

_BLOCK_RESOLUTION = 16  # voxels per TSDF block edge (Open3D's default and its tutorials' choice)
_CPU = o3c.Device("CPU:0")


def _tensor(array: np.ndarray, dtype: o3c.Dtype) -> o3c.Tensor:
    """An Open3D CPU tensor owning a copy of ``array`` converted to ``dtype``."""
    return o3c.Tensor(np.ascontiguousarray(array), dtype, _CPU)


@dataclass(frozen=True)
class BaselineSettings:
    """Parameters shared by the baselines (SI units).

    Attributes:
        voxel_m: Voxel edge of the down-sampling grid and of the TSDF grid.
        min_range_m: Nearest acceptable z-depth (the paper's acceptable range, 30-45 cm).
        max_range_m: Farthest acceptable z-depth.
        tsdf_trunc_m: TSDF truncation distance; None: 4 voxels (8 mm at 2 mm voxels). That is at least
            3 sigma of the D415 depth noise up to about 1 m (sigma ~2.4 mm at 1 m, ~0.3 mm at 0.35 m at
            848x480); with the paper's 5 mm noise model give at least 15 mm.
        bbox_min: Lower corner (base frame) of the region to merge; points outside are dropped first.
        bbox_max: Upper corner of that region; give both corners or neither.
        tsdf_depth_max_m: Depths beyond this are ignored by the TSDF without the range filter (the
            simulated D415's far limit); with the range filter ``max_range_m`` applies.
        tsdf_min_observations: Surface points come only from voxels integrated at least this often
            (suppresses one-frame speckle; Open3D's default threshold 3.0 means 4).
        tsdf_block_count: Initial number of 16^3-voxel blocks of the TSDF hash map. Open3D allocates and
            zeroes them up front (32 KiB each with float32 tsdf and weight: 10 000 blocks = 330 MB) and
            rehashes to twice the size when they run out, so this is a starting estimate, not a limit: a
            2 mm grid needs roughly two blocks per 32 x 32 mm of observed surface, about 2000 per m^2.
        merge_voxels: The append baselines fold their per-frame voxel sums into the running state once
            this many voxel entries are pending (bounds the pending buffer; larger is faster).
    """

    voxel_m: float = 0.002
    min_range_m: float = 0.30
    max_range_m: float = 0.45
    tsdf_trunc_m: float | None = None
    bbox_min: tuple[float, float, float] | None = None
    bbox_max: tuple[float, float, float] | None = None
    tsdf_depth_max_m: float = 3.0
    tsdf_min_observations: int = 3
    tsdf_block_count: int = 10_000
    merge_voxels: int = 2_000_000

    def __post_init__(self) -> None:
        """Reject settings without a physical meaning, so a typo fails here and not mid-merge."""
        if not self.voxel_m > 0:
            raise ValueError(f"voxel_m is {self.voxel_m}; expected a positive size")
        if not 0 <= self.min_range_m < self.max_range_m:
            raise ValueError(f"acceptable range {self.min_range_m}-{self.max_range_m} m is empty")
        if self.tsdf_trunc_m is not None and not self.tsdf_trunc_m > 0:
            raise ValueError(f"tsdf_trunc_m is {self.tsdf_trunc_m}; expected a positive distance")
        if (self.bbox_min is None) != (self.bbox_max is None):
            raise ValueError("give both bbox_min and bbox_max, or neither")
        if self.bbox_min is not None and self.bbox_max is not None:
            if len(self.bbox_min) != 3 or len(self.bbox_max) != 3:
                raise ValueError("bbox_min and bbox_max must have three coordinates")
            if not all(lo < hi for lo, hi in zip(self.bbox_min, self.bbox_max, strict=True)):
                raise ValueError(f"bbox {self.bbox_min} - {self.bbox_max} is empty")
        if self.tsdf_min_observations < 1 or self.tsdf_block_count < 1 or self.merge_voxels < 1:
            raise ValueError("tsdf_min_observations, tsdf_block_count and merge_voxels must be >= 1")

    @property
    def trunc_m(self) -> float:
        """The TSDF truncation distance in effect."""
        return self.tsdf_trunc_m if self.tsdf_trunc_m is not None else 4.0 * self.voxel_m


@dataclass
class MergedCloud:
    """The output of a merge method.

    Attributes:
        points: (N, 3) float64 points in the base frame, metres.
        normals: (N, 3) unit normals, or None where the method has none.
        counts: (N,) observations behind each point (points per voxel; TSDF: integrations of the
            nearest voxel), or None.
        seconds: Time spent in the method itself, excluding the time the frame iterator took to
            produce the frames (reading and decoding them is the source's cost, not the method's).
        frames: Frames consumed.
    """

    points: np.ndarray
    normals: np.ndarray | None
    counts: np.ndarray | None
    seconds: float
    frames: int


class VoxelAccumulator:
    """Per-voxel point sums over a stream of point batches, in memory bounded by the voxel count.

    The grid is anchored at the origin: voxel ``floor(p / voxel_m)``. Each batch is reduced to its
    voxels at once (numpy ``unique`` + ``bincount``); the reduced batches wait in a pending list and are
    folded into the sorted state (``searchsorted`` + ``insert``) once ``merge_voxels`` entries are
    pending, so the state holds one entry per voxel however many batches hit it.

    Args:
        voxel_m: Voxel edge, metres.
        merge_voxels: Pending voxel entries that trigger a fold into the state.
    """

    def __init__(self, voxel_m: float, merge_voxels: int = 2_000_000) -> None:
        self.voxel_m = voxel_m
        self.merge_voxels = merge_voxels
        self._keys = np.empty(0, dtype=np.int64)  # sorted packed voxel coordinates
        self._sums = np.empty((0, 3), dtype=np.float64)
        self._counts = np.empty(0, dtype=np.int64)
        self._pending: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._pending_len = 0

    def add(self, points: np.ndarray) -> None:
        """Add (N, 3) points (metres).

        Raises:
            MergeError: A point lies beyond the +-2^20 voxels the packed keys can address.
        """
        if len(points) == 0:
            return
        keys = pack_cells(np.floor(points / self.voxel_m).astype(np.int64), checked=True)
        self._pending.append(_reduce(keys, points, np.ones(len(keys), dtype=np.int64)))
        self._pending_len += len(self._pending[-1][0])
        if self._pending_len >= self.merge_voxels:
            self.flush()

    def flush(self) -> None:
        """Fold the pending batches into the state."""
        if not self._pending:
            return
        keys, sums, counts = (np.concatenate(parts) for parts in zip(*self._pending, strict=True))
        self._pending, self._pending_len = [], 0
        keys, sums, counts = _reduce(keys, sums, counts)
        self._fold(keys, sums, counts)

    def _fold(self, keys: np.ndarray, sums: np.ndarray, counts: np.ndarray) -> None:
        """Add unique sorted voxel entries to the sorted state."""
        at = np.searchsorted(self._keys, keys)
        found = at < len(self._keys)
        found[found] = self._keys[at[found]] == keys[found]
        # Keys are unique on both sides, so the fancy-indexed += never repeats an index.
        self._sums[at[found]] += sums[found]
        self._counts[at[found]] += counts[found]
        new = ~found
        # Insertion before sorted positions keeps the state sorted (equal positions keep their order).
        self._keys = np.insert(self._keys, at[new], keys[new])
        self._sums = np.insert(self._sums, at[new], sums[new], axis=0)
        self._counts = np.insert(self._counts, at[new], counts[new])

    @property
    def voxels(self) -> int:
        """Voxels in the state (call :meth:`flush` first to include the pending batches)."""
        return len(self._keys)

    @property
    def nbytes(self) -> int:
        """Bytes held: the state and the pending batches."""
        pending = sum(a.nbytes for batch in self._pending for a in batch)
        return int(self._keys.nbytes + self._sums.nbytes + self._counts.nbytes + pending)

    def means(self) -> tuple[np.ndarray, np.ndarray]:
        """The voxel means (M, 3) and point counts (M,), ordered by x, then y, then z."""
        self.flush()
        # The state is in key order (z, then y, then x): the output keeps its x-major order.
        order = np.lexsort(unpack_keys(self._keys).T[::-1])
        return self._sums[order] / self._counts[order, None], self._counts[order]


def _reduce(
    keys: np.ndarray, sums: np.ndarray, counts: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sum the rows of ``sums`` and ``counts`` that share a key; the keys come out sorted and unique."""
    unique, inverse = np.unique(keys, return_inverse=True)
    total = np.column_stack(
        [np.bincount(inverse, weights=sums[:, k], minlength=len(unique)) for k in range(3)]
    )
    return unique, total, np.bincount(inverse, weights=counts, minlength=len(unique)).astype(np.int64)


def append_voxel(
    frames: Iterable[PosedFrame], camera: CameraIntrinsics, settings: BaselineSettings
) -> MergedCloud:
    """B1/B2: append every frame's points (no range filter) and voxel down-sample them.

    Args:
        frames: Posed depth frames, consumed once.
        camera: Intrinsics of the depth images.
        settings: Voxel size and optional bounding box.

    Returns:
        Voxel means with their point counts; no normals.
    """
    return _append(frames, camera, settings, range_filter=False)


def append_range(
    frames: Iterable[PosedFrame], camera: CameraIntrinsics, settings: BaselineSettings
) -> MergedCloud:
    """B3: as :func:`append_voxel`, keeping only points with z-depth in the acceptable range."""
    return _append(frames, camera, settings, range_filter=True)


def _append(
    frames: Iterable[PosedFrame], camera: CameraIntrinsics, settings: BaselineSettings, range_filter: bool
) -> MergedCloud:
    acc = VoxelAccumulator(settings.voxel_m, settings.merge_voxels)
    seconds, count = 0.0, 0
    for frame in frames:
        start = time.perf_counter()
        depth = _in_range(frame.depth_m, settings) if range_filter else frame.depth_m
        acc.add(_crop(_to_base(camera.backproject(depth), frame.base_T_camera), settings))
        seconds += time.perf_counter() - start
        count += 1
    start = time.perf_counter()
    points, counts = acc.means()
    return MergedCloud(points, None, counts, seconds + time.perf_counter() - start, count)


def _in_range(depth_m: np.ndarray, settings: BaselineSettings) -> np.ndarray:
    """The depth image with out-of-range pixels (and NaN, which compares false) set to no data."""
    with np.errstate(invalid="ignore"):
        keep = (depth_m >= settings.min_range_m) & (depth_m <= settings.max_range_m)
    return np.where(keep, depth_m, np.float32(0.0)).astype(np.float32, copy=False)


def _to_base(points: np.ndarray, base_T_camera: np.ndarray) -> np.ndarray:
    """Optical-frame points to the base frame.

    Elementwise on purpose: a BLAS matmul of an (N, 3) array wakes OpenBLAS threads that then spin
    against Open3D's own threads and slow the TSDF integration down.
    """
    x, y, z = (np.ascontiguousarray(points[:, k], dtype=np.float64) for k in range(3))
    out = np.empty((len(points), 3), dtype=np.float64)
    for row in range(3):
        r = base_T_camera[row]
        out[:, row] = x * r[0] + y * r[1] + z * r[2] + r[3]
    return out


def _inside(points: np.ndarray, settings: BaselineSettings) -> np.ndarray | None:
    """Mask of the points inside the settings' bounding box, or None without one."""
    if settings.bbox_min is None or settings.bbox_max is None:
        return None
    lo, hi = np.asarray(settings.bbox_min), np.asarray(settings.bbox_max)
    return np.asarray(np.all((points >= lo) & (points <= hi), axis=1))


def _crop(points: np.ndarray, settings: BaselineSettings) -> np.ndarray:
    keep = _inside(points, settings)
    return points if keep is None else points[keep]


def tsdf(
    frames: Iterable[PosedFrame],
    camera: CameraIntrinsics,
    settings: BaselineSettings,
    *,
    range_filter: bool = False,
) -> MergedCloud:
    """Open3D TSDF fusion (``VoxelBlockGrid``, CPU), then the zero-crossing point cloud.

    Grid: ``voxel_m`` voxels in 16^3 blocks, float32 tsdf and weight, truncation
    ``settings.trunc_m``. Each frame is integrated with its float32 metre depth (``depth_scale`` 1), the
    pinhole intrinsics and the extrinsic ``inverse(base_T_camera)``. Open3D samples the depth at
    ``int(u)`` of the projected voxel, i.e. it treats pixel ``i`` as covering ``[i, i + 1)``, whereas ROS
    puts pixel centres at integer coordinates; the principal point is therefore passed shifted by +0.5
    px (rounding to the nearest pixel), and the depth image padded with one empty column and row so that
    Open3D's bounds test (``u <= width - 1``) keeps the last column and row. Blocks are allocated from the
    frame's back-projected points (Open3D's depth-image variant samples every fourth pixel and misses
    blocks on small images).

    Args:
        frames: Posed depth frames, consumed once.
        camera: Intrinsics of the depth images (no distortion: the TSDF projects with a pinhole).
        settings: Voxel, truncation, ranges, bounding box and TSDF sizing.
        range_filter: Keep only depths in the acceptable range (otherwise up to ``tsdf_depth_max_m``).

    Returns:
        Surface points with TSDF-gradient normals and, as counts, the integration weight of the nearest
        voxel (frames that observed it).

    Raises:
        MergeError: The camera has lens distortion.
    """
    grid = _TsdfGrid(camera, settings, range_filter)
    seconds, count = 0.0, 0
    for frame in frames:
        start = time.perf_counter()
        grid.integrate(frame)
        seconds += time.perf_counter() - start
        count += 1
    start = time.perf_counter()
    points, normals, counts = grid.extract()
    return MergedCloud(points, normals, counts, seconds + time.perf_counter() - start, count)


class _TsdfGrid:
    """An Open3D voxel block grid with the conventions of :func:`tsdf`."""

    def __init__(self, camera: CameraIntrinsics, settings: BaselineSettings, range_filter: bool) -> None:
        if any(camera.distortion):
            raise MergeError(
                f"the TSDF baseline needs undistorted depth; the camera has {camera.distortion_model} "
                f"distortion {camera.distortion}"
            )
        self._camera, self._settings, self._range_filter = camera, settings, range_filter
        self._depth_max = settings.max_range_m if range_filter else settings.tsdf_depth_max_m
        self._trunc_voxels = settings.trunc_m / settings.voxel_m
        self._grid = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight"),
            attr_dtypes=(o3c.float32, o3c.float32),
            attr_channels=(o3c.SizeVector([1]), o3c.SizeVector([1])),
            voxel_size=settings.voxel_m,
            block_resolution=_BLOCK_RESOLUTION,
            block_count=settings.tsdf_block_count,
            device=_CPU,
        )
        k = [[camera.fx, 0.0, camera.cx + 0.5], [0.0, camera.fy, camera.cy + 0.5], [0.0, 0.0, 1.0]]
        self._intrinsic = _tensor(np.array(k), o3c.float64)
        # The padded depth buffer; the tensor shares its memory, so filling the buffer fills the image.
        self._buffer = np.zeros((camera.height + 1, camera.width + 1), dtype=np.float32)
        self._image = o3d.t.geometry.Image(o3c.Tensor.from_numpy(self._buffer))

    def integrate(self, frame: PosedFrame) -> None:
        """Integrate one frame."""
        depth, points = self._depth_and_points(frame)
        if len(points) == 0:
            return
        self._buffer[:-1, :-1] = depth
        rotation, origin = frame.base_T_camera[:3, :3], frame.base_T_camera[:3, 3]
        extrinsic = np.eye(4)
        extrinsic[:3, :3], extrinsic[:3, 3] = rotation.T, -rotation.T @ origin  # rigid inverse
        cloud = o3d.t.geometry.PointCloud(_tensor(points, o3c.float32))  # block touch reads float32
        blocks = self._grid.compute_unique_block_coordinates(cloud, self._trunc_voxels)
        self._grid.integrate(
            blocks,
            self._image,
            self._intrinsic,
            _tensor(extrinsic, o3c.float64),
            1.0,
            self._depth_max,
            self._trunc_voxels,
        )

    def _depth_and_points(self, frame: PosedFrame) -> tuple[np.ndarray, np.ndarray]:
        """The depth to integrate (no-data, out-of-range and out-of-box pixels at 0) and its base points."""
        s = self._settings
        depth = np.nan_to_num(frame.depth_m.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        if self._range_filter:
            depth = _in_range(depth, s)
        depth[depth > self._depth_max] = 0.0
        valid = np.flatnonzero(depth > 0)
        rays = self._camera.rays.reshape(-1, 3)[valid]
        points = _to_base(rays * depth.reshape(-1)[valid, None], frame.base_T_camera)
        inside = _inside(points, s)
        if inside is not None:
            depth.reshape(-1)[valid[~inside]] = 0.0  # a view: depth is a fresh contiguous array
            points = points[inside]
        return depth, points

    def extract(self) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Zero-crossing points (float64), their normals and the weight of their nearest voxel."""
        empty = np.empty((0, 3), dtype=np.float64)
        if self._grid.hashmap().size() == 0:
            return empty, empty.copy(), np.empty(0, dtype=np.int64)
        threshold = self._settings.tsdf_min_observations - 0.5  # Open3D keeps weight > threshold
        try:
            cloud = self._grid.extract_point_cloud(weight_threshold=threshold)
        except RuntimeError as error:
            # Open3D 0.20 fails building the (absent) colours of an empty extraction instead of
            # returning an empty cloud.
            if "shape {0}" not in str(error):
                raise
            return empty, empty.copy(), np.empty(0, dtype=np.int64)
        points = cloud.point.positions.numpy().astype(np.float64)
        normals = cloud.point.normals.numpy().astype(np.float64) if "normals" in cloud.point else None
        return points, normals, self._weights(points)

    def _weights(self, points: np.ndarray) -> np.ndarray:
        """Integration weight of the voxel sample nearest each point (voxel samples at i * voxel)."""
        voxel = np.rint(points / self._settings.voxel_m).astype(np.int64)
        block = np.floor_divide(voxel, _BLOCK_RESOLUTION)
        local = voxel - block * _BLOCK_RESOLUTION
        found, mask = self._grid.hashmap().find(_tensor(block, o3c.int32))
        found = found.numpy().reshape(-1).astype(np.int64)
        mask = mask.numpy().reshape(-1).astype(bool)
        r = _BLOCK_RESOLUTION
        # Voxels are stored z-major within a block: ((buffer * r + z) * r + y) * r + x.
        flat = ((found * r + local[:, 2]) * r + local[:, 1]) * r + local[:, 0]
        weights = self._grid.attribute("weight").numpy().reshape(-1)
        out = np.zeros(len(points), dtype=np.int64)
        out[mask] = np.rint(weights[flat[mask]]).astype(np.int64)
        return out
