"""Small recordings, their mutations and option values, as hypothesis strategies for the fuzz campaign.

Not a test module. A recording is either written whole by :func:`factory.write_scan` and then damaged
byte by byte (:class:`ByteMutation`), or written message by message from a drawn :class:`ScanSpec`
whose fields put bad values where a real recorder could: non-finite depth, intrinsics, joints and
transforms, wrong encodings, shuffled and repeated stamps, missing topics.
"""

from __future__ import annotations

import math
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, get_args

import numpy as np
from factory import (
    DEPTH_TOPIC,
    DISTORTION,
    FIRST_STAMP_NS,
    INFO_TOPIC,
    JOINT_NAMES,
    OPTICAL_FRAME,
    camera_chain,
    depth_frame,
    joint_positions,
    write_scan,
)
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from cellscan.recordings.formats.writer import Format, RecordingWriter

if TYPE_CHECKING:
    from collections.abc import Sequence

FORMATS: tuple[Format, ...] = get_args(Format)
WIDTH, HEIGHT = 16, 12
FRAME_PERIOD_NS = 33_333_333
JOINT_PERIOD_NS = 20_000_000
# Merge settings that let the cylinder merge keep points of 16x12 frames (pixels ~3 cm apart at 0.37 m).
MERGE_ARGS = ("--voxel", "0.02", "--normal-radius", "0.1", "--radius", "0.01", "--min-points", "1")

Topic = Literal["depth", "camera_info", "joints", "tf_static"]


def recording_path(folder: Path, fmt: Format) -> Path:
    """Where a recording of ``fmt`` goes in ``folder``: a file for ros1 and mcap-*, a bag folder else."""
    return folder / {"ros1": "scan.bag", "mcap-ros1": "scan.mcap", "mcap-ros2": "scan.mcap"}.get(fmt, "scan")


def write_base(folder: Path, fmt: Format, encoding: str = "16UC1") -> Path:
    """A valid three-frame 16x12 scan of ``fmt`` in ``folder`` (the input the byte mutations damage)."""
    folder.mkdir(parents=True, exist_ok=True)
    path = recording_path(folder, fmt)
    write_scan(path, fmt, n_frames=3, width=WIDTH, height=HEIGHT, encoding=encoding, joint_rate=50.0)
    return path


# --- byte mutations -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class ByteMutation:
    """Damage to one file of a recording.

    Attributes:
        target: ``"data"`` (the bag, MCAP or storage file) or ``"metadata"`` (a ROS 2 bag's
            metadata.yaml; the data file for single-file formats).
        truncate: Keep this fraction of the file (None: keep it whole).
        flips: (fraction of the file, xor mask) pairs: the byte there is xor-ed with the mask.
    """

    target: Literal["data", "metadata"]
    truncate: float | None
    flips: tuple[tuple[float, int], ...]

    def apply(self, source: Path, dest: Path) -> Path:
        """Copy the recording ``source`` to ``dest`` and damage the copy; return the copy's path."""
        if source.is_dir():
            shutil.copytree(source, dest)
            files = sorted(p for p in dest.iterdir() if p.name != "metadata.yaml")
            victim = dest / "metadata.yaml" if self.target == "metadata" else files[0]
        else:
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(source, dest)
            victim = dest
        data = bytearray(victim.read_bytes())
        for where, mask in self.flips:
            if data:
                data[min(int(where * len(data)), len(data) - 1)] ^= mask
        if self.truncate is not None:
            del data[int(self.truncate * len(data)) :]
        victim.write_bytes(bytes(data))
        return dest

    @property
    def truncates(self) -> bool:
        """True when the mutation cuts the file short."""
        return self.truncate is not None


fractions = st.floats(0.0, 1.0, allow_nan=False, exclude_max=True)
byte_mutations = st.builds(
    ByteMutation,
    target=st.sampled_from(["data", "data", "metadata"]),
    truncate=st.none() | fractions,
    flips=st.lists(st.tuples(fractions, st.integers(1, 255)), max_size=4).map(tuple),
)


# --- message-level mutations --------------------------------------------------------------------------

BAD_FLOATS = (math.nan, math.inf, -math.inf, 0.0, -1.0, 1e308, -1e308, 5e-324)
ENCODINGS = ("16UC1", "mono16", "32FC1")
WRONG_ENCODINGS = ("rgb8", "", "16uc1", "mono8", "8UC1", "16UC1 ", "32FC1", "16UC1", "bgra8", "\u00fc")


@dataclass(frozen=True)
class FrameSpec:
    """One depth frame as written.

    Attributes:
        stamp_ns: Header stamp (may be zero, negative for ROS 2, repeated or out of order).
        log_ns: Log time (the order the recorder saw it).
        encoding: Encoding string written into the message (a wrong one is a mutation).
        nonfinite: For float frames: the fraction of pixels replaced by ``bad_value``.
        bad_value: The value those pixels take.
        bigendian: Set ``is_bigendian``.
        step_delta: Added to the correct row step.
    """

    stamp_ns: int
    log_ns: int
    encoding: str | None = None
    nonfinite: float = 0.0
    bad_value: float = math.nan
    bigendian: bool = False
    step_delta: int = 0


@dataclass(frozen=True)
class ScanSpec:
    """A small scan whose every field may carry a bad value.

    Attributes:
        encoding: The frames' true encoding (``16UC1``, ``mono16``, ``32FC1``).
        compressed: Write compressedDepth PNG messages instead of raw images.
        frames: The frames, in the order they are written.
        k_edits: (index into K, value) replacements in the camera_info.
        d_edit: A value put into D[0] (None: the usual coefficients).
        size_delta: Added to camera_info's (width, height).
        joint_edits: (sample index, joint index, value) replacements in the joint states.
        joint_names: Names the joint states carry.
        tf_quaternion: The hand-eye's rotation as written (xyzw; None: the true one).
        tf_translation: Replaces the hand-eye's translation.
        missing: Topics left out.
    """

    encoding: str
    compressed: bool
    frames: tuple[FrameSpec, ...]
    k_edits: tuple[tuple[int, float], ...] = ()
    d_edit: float | None = None
    size_delta: tuple[int, int] = (0, 0)
    joint_edits: tuple[tuple[int, int, float], ...] = ()
    joint_names: tuple[str, ...] = JOINT_NAMES
    tf_quaternion: tuple[float, float, float, float] | None = None
    tf_translation: tuple[float, float, float] | None = None
    missing: frozenset[Topic] = field(default_factory=frozenset)

    @property
    def nonfinite_depth(self) -> bool:
        """True when some written float depth pixel is NaN or infinite."""
        return self.encoding == "32FC1" and any(
            f.nonfinite > 0 and not math.isfinite(f.bad_value) for f in self.frames
        )

    @property
    def broken_hand_eye(self) -> bool:
        """True when the hand-eye link of /tf_static is no rigid motion (non-finite, zero quaternion)."""
        values = [*(self.tf_quaternion or ()), *(self.tf_translation or ())]
        zero = self.tf_quaternion is not None and not any(self.tf_quaternion)
        return zero or not all(math.isfinite(v) for v in values)

    @property
    def nonfinite_intrinsics(self) -> bool:
        """True when K or D holds a non-finite number."""
        values = [v for _, v in self.k_edits] + ([] if self.d_edit is None else [self.d_edit])
        return not all(math.isfinite(v) for v in values)


@st.composite
def frame_specs(draw: st.DrawFn, encoding: str) -> tuple[FrameSpec, ...]:
    """1-4 frames: stamps regular or shuffled, repeated, zero, negative; some with a wrong encoding."""
    n = draw(st.integers(1, 4))
    regular = [FIRST_STAMP_NS + i * FRAME_PERIOD_NS for i in range(n)]
    order = draw(st.permutations(range(n))) if draw(st.booleans()) else list(range(n))
    frames = []
    for position, i in enumerate(order):
        stamp = draw(
            st.sampled_from([regular[i], regular[i], regular[i], regular[0], 0, -5 * 10**9, regular[i] - 1])
        )
        log = draw(st.sampled_from([regular[i], regular[position], regular[i] + 1]))
        float_frame = encoding == "32FC1"
        frames.append(
            FrameSpec(
                stamp_ns=stamp,
                log_ns=log,
                encoding=draw(st.none() | st.none() | st.sampled_from(WRONG_ENCODINGS)),
                nonfinite=draw(st.sampled_from([0.0, 0.0, 0.1, 0.5, 1.0])) if float_frame else 0.0,
                bad_value=draw(st.sampled_from(BAD_FLOATS)),
                bigendian=draw(st.booleans()) if draw(st.integers(0, 4)) == 0 else False,
                step_delta=draw(st.sampled_from([0, 0, 0, 0, -2, 2, -(10**6)])),
            )
        )
    return tuple(frames)


def _rare(strategy: st.SearchStrategy[Any], default: Any) -> st.SearchStrategy[Any]:
    """``strategy`` one time in three, else ``default``: most scans carry few mutations at once."""
    return st.one_of(st.just(default), st.just(default), strategy)


@st.composite
def scan_specs(draw: st.DrawFn) -> ScanSpec:
    """A :class:`ScanSpec` with a few drawn mutations."""
    encoding = draw(st.sampled_from(ENCODINGS))
    bad = st.sampled_from(BAD_FLOATS)
    return ScanSpec(
        encoding=encoding,
        compressed=draw(st.booleans()),
        frames=draw(frame_specs(encoding)),
        k_edits=draw(
            _rare(st.lists(st.tuples(st.integers(0, 8), bad), min_size=1, max_size=2).map(tuple), ())
        ),
        d_edit=draw(_rare(bad, None)),
        size_delta=draw(_rare(st.tuples(st.integers(-16, 2), st.integers(-12, 2)), (0, 0))),
        joint_edits=draw(
            _rare(
                st.lists(st.tuples(st.integers(0, 20), st.integers(0, 5), bad), min_size=1, max_size=30).map(
                    tuple
                ),
                (),
            )
        ),
        joint_names=draw(
            _rare(st.sampled_from([JOINT_NAMES[:5], (*JOINT_NAMES[:5], "joint_x"), ("a",) * 6]), JOINT_NAMES)
        ),
        tf_quaternion=draw(_rare(st.tuples(bad, bad, bad, bad) | st.just((0.0, 0.0, 0.0, 0.0)), None)),
        tf_translation=draw(_rare(st.tuples(bad, bad, bad), None)),
        missing=draw(
            _rare(
                st.frozensets(st.sampled_from(["depth", "camera_info", "joints", "tf_static"]), min_size=1),
                frozenset(),
            )
        ),
    )


class _Messages:
    """Builds messages from a writer's type store, field names matched case-insensitively (K vs k)."""

    def __init__(self, writer: RecordingWriter, ros1: bool) -> None:
        self.store = writer.typestore
        self.ros1 = ros1

    def make(self, msgtype: str, **fields: Any) -> Any:
        names = {name.lower(): name for name, _ in self.store.fielddefs[msgtype][1]}
        return self.store.types[msgtype](**{names[k.lower()]: v for k, v in fields.items()})

    def header(self, stamp_ns: int, frame_id: str, seq: int = 0) -> Any:
        sec, nanosec = divmod(stamp_ns, 10**9)
        if self.ros1:
            sec = max(sec, 0)  # ROS 1 seconds are unsigned
        stamp = self.make("builtin_interfaces/msg/Time", sec=sec, nanosec=nanosec)
        extra = {"seq": seq} if self.ros1 else {}
        return self.make("std_msgs/msg/Header", stamp=stamp, frame_id=frame_id, **extra)


def _depth_message(m: _Messages, spec: ScanSpec, frame: FrameSpec, index: int) -> tuple[str, Any]:
    rng = np.random.default_rng(index)
    pixels = depth_frame(rng, WIDTH, HEIGHT, spec.encoding)
    if frame.nonfinite:
        flat = pixels.reshape(-1)
        flat[: round(frame.nonfinite * flat.size)] = np.float32(frame.bad_value)
    header = m.header(frame.stamp_ns, OPTICAL_FRAME, index)
    encoding = frame.encoding if frame.encoding is not None else spec.encoding
    if spec.compressed:
        import io

        from PIL import Image

        png = io.BytesIO()
        counts = (
            pixels if pixels.dtype.kind == "u" else np.nan_to_num(pixels * 1000, nan=0, posinf=0, neginf=0)
        )
        Image.fromarray(np.clip(counts, 0, 65535).astype("<u2")).save(png, format="PNG")
        data = b"\0" * 12 + png.getvalue()
        fmt = f"{encoding}; compressedDepth png"
        msg = m.make(
            "sensor_msgs/msg/CompressedImage", header=header, format=fmt, data=np.frombuffer(data, np.uint8)
        )
        return "sensor_msgs/msg/CompressedImage", msg
    raw = pixels.astype(pixels.dtype.newbyteorder(">" if frame.bigendian else "<"))
    step = max(0, WIDTH * raw.itemsize + frame.step_delta)
    msg = m.make(
        "sensor_msgs/msg/Image",
        header=header,
        height=HEIGHT,
        width=WIDTH,
        encoding=encoding,
        is_bigendian=int(frame.bigendian),
        step=step,
        data=np.frombuffer(raw.tobytes(), np.uint8).copy(),
    )
    return "sensor_msgs/msg/Image", msg


def _camera_info(m: _Messages, spec: ScanSpec, stamp_ns: int) -> Any:
    k = np.array([[WIDTH * 0.7, 0.0, (WIDTH - 1) / 2], [0.0, WIDTH * 0.7, (HEIGHT - 1) / 2], [0.0, 0.0, 1.0]])
    flat = k.reshape(-1)
    for index, value in spec.k_edits:
        flat[index] = value
    d = np.array(DISTORTION)
    if spec.d_edit is not None:
        d[0] = spec.d_edit
    roi = m.make(
        "sensor_msgs/msg/RegionOfInterest", x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
    )
    return m.make(
        "sensor_msgs/msg/CameraInfo",
        header=m.header(stamp_ns, OPTICAL_FRAME),
        height=HEIGHT + spec.size_delta[1],
        width=WIDTH + spec.size_delta[0],
        distortion_model="plumb_bob",
        d=d,
        k=flat,
        r=np.eye(3).reshape(-1),
        p=np.hstack([flat.reshape(3, 3), np.zeros((3, 1))]).reshape(-1),
        binning_x=0,
        binning_y=0,
        roi=roi,
    )


def _tf_static(m: _Messages, spec: ScanSpec, stamp_ns: int) -> Any:
    transforms = []
    for i, (parent, child, matrix) in enumerate(camera_chain()):
        quat = Rotation.from_matrix(matrix[:3, :3]).as_quat()
        translation: Sequence[float] = tuple(float(v) for v in matrix[:3, 3])
        if i == 0 and spec.tf_quaternion is not None:
            quat = np.array(spec.tf_quaternion)
        if i == 0 and spec.tf_translation is not None:
            translation = spec.tf_translation
        x, y, z = (float(v) for v in translation)
        qx, qy, qz, qw = (float(v) for v in quat)
        transform = m.make(
            "geometry_msgs/msg/Transform",
            translation=m.make("geometry_msgs/msg/Vector3", x=x, y=y, z=z),
            rotation=m.make("geometry_msgs/msg/Quaternion", x=qx, y=qy, z=qz, w=qw),
        )
        transforms.append(
            m.make(
                "geometry_msgs/msg/TransformStamped",
                header=m.header(stamp_ns, parent),
                child_frame_id=child,
                transform=transform,
            )
        )
    return m.make("tf2_msgs/msg/TFMessage", transforms=transforms)


def write_spec(path: Path, fmt: Format, spec: ScanSpec) -> Path:
    """Write the scan ``spec`` describes as a ``fmt`` recording at ``path``; return ``path``."""
    ros1 = fmt in {"ros1", "mcap-ros1"}
    log_times = [f.log_ns for f in spec.frames]
    first, last = min(log_times), max(log_times)
    joint_stamps = list(range(first - 100_000_000, last + 100_000_001, JOINT_PERIOD_NS))
    # Log times must be positive for every writer; a message logged later than drawn keeps its header.
    start = max(first - 100_000_000, 1)
    with RecordingWriter(path, fmt) as writer:
        m = _Messages(writer, ros1)
        if "tf_static" not in spec.missing:
            writer.write("/tf_static", "tf2_msgs/msg/TFMessage", _tf_static(m, spec, start), start)
        if "joints" not in spec.missing:
            for i, stamp in enumerate(joint_stamps):
                position = joint_positions(len(spec.joint_names), (stamp - FIRST_STAMP_NS) / 1e9)
                for sample, joint, value in spec.joint_edits:
                    if sample == i and joint < position.size:
                        position[joint] = value
                msg = m.make(
                    "sensor_msgs/msg/JointState",
                    header=m.header(stamp, "", i),
                    name=list(spec.joint_names),
                    position=position,
                    velocity=np.zeros(0),
                    effort=np.zeros(0),
                )
                writer.write("/joint_states", "sensor_msgs/msg/JointState", msg, max(stamp, 1))
        for index, frame in enumerate(spec.frames):
            log = max(frame.log_ns, 1)
            if "camera_info" not in spec.missing:
                info = _camera_info(m, spec, frame.stamp_ns)
                writer.write(INFO_TOPIC, "sensor_msgs/msg/CameraInfo", info, log)
            if "depth" not in spec.missing:
                msgtype, msg = _depth_message(m, spec, frame, index)
                writer.write(DEPTH_TOPIC, msgtype, msg, log)
    return path


# --- option values ------------------------------------------------------------------------------------

GARBAGE = (
    "",
    " ",
    "nan",
    "NaN",
    "-nan",
    "inf",
    "-inf",
    "+inf",
    "1e400",
    "-1e400",
    "abc",
    "1,2",
    "0x10",
    "1_0",
    "\u0661",
)
numbers_text = st.one_of(
    st.sampled_from(
        ["0", "-0", "-1", "1e-300", "5e-324", "1e300", "1e18", "9223372036854775808", "0.5", "1", "3"]
    ),
    st.sampled_from(GARBAGE),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-(10**20), 10**20).map(str),
    st.floats(1e-6, 10.0).map(lambda v: f"{v:.6g}"),
)
"""Text given to a numeric option: plausible, zero, negative, huge, tiny, non-finite and garbage."""


def vector_text(n: int) -> st.SearchStrategy[str]:
    """Comma-separated lists of about ``n`` numbers, some of them bad."""
    item = st.one_of(st.floats(-2.0, 2.0).map(lambda v: f"{v:.4g}"), numbers_text)
    return st.lists(item, min_size=max(0, n - 1), max_size=n + 1).map(",".join)


def parsed(text: str) -> float | None:
    """``text`` as Python reads a float, or None when it is not one (the oracle for the option types)."""
    try:
        return float(text)
    except ValueError:
        return None


def is_count(text: str) -> bool:
    """True when click's ``IntRange(min=1)`` accepts ``text``."""
    try:
        return int(text) >= 1
    except ValueError:
        return False


def is_positive(text: str) -> bool:
    """True when a positive finite number is what ``text`` says."""
    value = parsed(text)
    return value is not None and math.isfinite(value) and value > 0


def is_non_negative(text: str) -> bool:
    """True when a non-negative finite number is what ``text`` says."""
    value = parsed(text)
    return value is not None and math.isfinite(value) and value >= 0


def is_clock_offset(text: str) -> bool:
    """True when ``text`` is a finite offset within +-4e9 s."""
    value = parsed(text)
    return value is not None and math.isfinite(value) and abs(value) <= 4e9


def is_numbers(text: str, counts: tuple[int, ...]) -> bool:
    """True when ``text`` is comma- or space-separated finite numbers, as many as one of ``counts``."""
    values = [parsed(item) for item in text.replace(",", " ").split()]
    return len(values) in counts and all(v is not None and math.isfinite(v) for v in values)


def is_box(text: str) -> bool:
    """True when ``text`` is a box ``xmin,ymin,zmin,xmax,ymax,zmax`` with each min below its max."""
    if not is_numbers(text, (6,)):
        return False
    v = [float(item) for item in text.replace(",", " ").split()]
    return all(a < b for a, b in zip(v[:3], v[3:], strict=True))
