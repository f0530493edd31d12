"""Every message on the bus, one class per key expression of DESIGN.md.

Conventions: `stamp_ns` is capture time in integer nanoseconds; frames are named in
`frame_id`; units are in field names where not SI-obvious. Arrays decode read-only.
"""

from __future__ import annotations

import zlib
from typing import Annotated

import numpy as np

from .classes import NUM_CLASSES
from .codec import Arr, Message, NonFinite, OneOf, SchemaError, message

F4 = "<f4"
F8 = "<f8"

TRACK_STATES = ("IDLE", "TRACKING", "LOST")
PHASES = (
    "PREFLIGHT", "TAKEOFF", "SEARCH", "APPROACH", "MAP", "SELECT", "FINAL",
    "HOLD", "RETURN", "LANDED", "DISARMED", "ABORTED", "FAILED",
)
COMMANDS = ("abort", "hold", "approve", "reject", "return", "land_now", "resume", "reset_map")
LANDED_STATES = ("UNKNOWN", "ON_GROUND", "IN_AIR", "TAKING_OFF", "LANDING")


def _now_ok(stamp_ns: int, name: str = "stamp_ns") -> None:
    if stamp_ns < 0:
        raise SchemaError(f"{name}: negative timestamp")


# ---- sensors --------------------------------------------------------------------------------


@message("camera_info")
class CameraInfo(Message):
    """Pinhole model of a camera (OpenCV convention; distortion k1 k2 p1 p2 k3)."""

    width: int
    height: int
    K: Annotated[np.ndarray, Arr(F8, (3, 3))]
    dist: Annotated[np.ndarray, Arr(F8, (5,))]
    frame_id: str = "camera"

    def validate(self) -> None:
        if not (0 < self.width <= 16384 and 0 < self.height <= 16384):
            raise SchemaError(f"camera_info.width/height: {self.width}x{self.height} out of range")


@message("camera_image")
class CameraImage(Message):
    """One camera frame: raw `rgb8` (H,W,3) uint8 or `jpeg` bytes (1-D uint8)."""

    stamp_ns: int
    seq: int
    encoding: Annotated[str, OneOf("rgb8", "mono8", "jpeg")]
    data: Annotated[np.ndarray, Arr("|u1", (None, None, None))] | None
    jpeg: bytes | None
    info: CameraInfo

    def validate(self) -> None:
        _now_ok(self.stamp_ns)
        if self.encoding == "jpeg":
            if self.jpeg is None or self.data is not None:
                raise SchemaError("camera_image.jpeg: jpeg encoding needs jpeg bytes and no data")
        else:
            if self.data is None or self.jpeg is not None:
                raise SchemaError("camera_image.data: raw encoding needs data and no jpeg")
            h, w, c = self.data.shape
            if (h, w) != (self.info.height, self.info.width):
                raise SchemaError(f"camera_image.data: {w}x{h} does not match info {self.info.width}x{self.info.height}")
            if c != (3 if self.encoding == "rgb8" else 1):
                raise SchemaError(f"camera_image.data: {c} channels for {self.encoding}")


@message("point_cloud")
class PointCloud(Message):
    """One LiDAR sweep in the sensor frame. `t_offset_ns` is each point's time after `stamp_ns`
    (the sweep start). xyz may hold NaN/inf as drivers emit them; consumers drop those."""

    stamp_ns: int
    seq: int
    frame_id: str
    xyz: Annotated[np.ndarray, Arr(F4, ("N", 3), finite=False)]
    intensity: Annotated[np.ndarray, Arr(F4, ("N",), finite=False)]
    t_offset_ns: Annotated[np.ndarray, Arr("<i4", ("N",))]
    ring: Annotated[np.ndarray, Arr("<u2", ("N",))]

    def validate(self) -> None:
        _now_ok(self.stamp_ns)


@message("imu_batch")
class ImuBatch(Message):
    """N >= 1 IMU samples in the IMU frame (one sample is N = 1). Accelerometer is specific
    force (reads +g up at rest), gyro in rad/s."""

    frame_id: str
    stamp_ns: Annotated[np.ndarray, Arr("<i8", ("N",))]
    gyro_radps: Annotated[np.ndarray, Arr(F8, ("N", 3))]
    accel_mps2: Annotated[np.ndarray, Arr(F8, ("N", 3))]

    def validate(self) -> None:
        if self.stamp_ns.shape[0] == 0:
            raise SchemaError("imu_batch.stamp_ns: empty batch")
        if (self.stamp_ns < 0).any():
            raise SchemaError("imu_batch.stamp_ns: negative timestamp")


# ---- vision ---------------------------------------------------------------------------------


@message("label_mask", version=2)
class LabelMask(Message):
    """Per-pixel class labels (H,W) uint8, zlib-compressed (lossless) or raw.

    valid_depth_m: (min, max) m, the view distances along the optical axis the model was trained
    on (its training altitudes), so a consumer can ignore labels seen from outside them; None:
    the model does not say. (Version 2 added it.)"""

    stamp_ns: int
    seq: int
    info: CameraInfo
    encoding: Annotated[str, OneOf("zlib", "raw")]
    height: int
    width: int
    data: bytes
    class_digest: str
    model: str
    valid_depth_m: Annotated[np.ndarray, Arr(F8, (2,))] | None = None

    def validate(self) -> None:
        _now_ok(self.stamp_ns)
        if self.valid_depth_m is not None and not 0 <= self.valid_depth_m[0] <= self.valid_depth_m[1]:
            raise SchemaError(f"label_mask.valid_depth_m: need 0 <= min <= max, got {self.valid_depth_m.tolist()}")
        if (self.height, self.width) != (self.info.height, self.info.width):
            raise SchemaError("label_mask.height/width: do not match info")
        if self.encoding == "raw" and len(self.data) != self.height * self.width:
            raise SchemaError(f"label_mask.data: {len(self.data)} bytes for {self.width}x{self.height}")

    @classmethod
    def from_labels(cls, labels: np.ndarray, *, stamp_ns: int, seq: int, info: CameraInfo,
                    class_digest: str, model: str, compress: bool = True, level: int = 1,
                    valid_depth_m: tuple[float, float] | None = None) -> LabelMask:
        """labels: (H,W) uint8 class indices."""
        labels = np.ascontiguousarray(labels, dtype=np.uint8)
        raw = labels.tobytes()
        return cls(stamp_ns=stamp_ns, seq=seq, info=info, encoding="zlib" if compress else "raw",
                   height=labels.shape[0], width=labels.shape[1],
                   data=zlib.compress(raw, level) if compress else raw,
                   class_digest=class_digest, model=model,
                   valid_depth_m=None if valid_depth_m is None else np.asarray(valid_depth_m, np.float64))

    def labels(self) -> np.ndarray:
        """(H,W) uint8 class indices; raises SchemaError on corrupt data or bad values."""
        raw = self.data
        if self.encoding == "zlib":
            try:
                d = zlib.decompressobj()
                raw = d.decompress(self.data, self.height * self.width + 1)
            except zlib.error as e:
                raise SchemaError(f"label_mask.data: corrupt zlib stream: {e}") from e
        if len(raw) != self.height * self.width:
            raise SchemaError(f"label_mask.data: {len(raw)} bytes for {self.width}x{self.height}")
        out = np.frombuffer(raw, dtype=np.uint8).reshape(self.height, self.width)
        if out.size and out.max() >= NUM_CLASSES:
            raise SchemaError(f"label_mask.data: label {int(out.max())} outside the class table")
        return out


@message("rotated_rect")
class RotatedRect(Message):
    """cv2.minAreaRect convention: centre (px), size (px), angle (deg)."""

    cx: float
    cy: float
    w: float
    h: float
    angle_deg: float


@message("candidate")
class Candidate(Message):
    id: int
    class_id: int
    area_px: int
    area_m2: float | None
    centroid_px: Annotated[np.ndarray, Arr(F8, (2,))]
    bbox_xywh: Annotated[np.ndarray, Arr("<i4", (4,))]
    rect: RotatedRect
    compactness: float
    score: float

    def validate(self) -> None:
        if not 0 <= self.class_id < NUM_CLASSES:
            raise SchemaError(f"candidate.class_id: {self.class_id} outside the class table")


@message("candidates")
class Candidates(Message):
    stamp_ns: int
    seq: int
    width: int
    height: int
    altitude_m: float | None
    candidates: list[Candidate]


@message("track", 2)
class Track(Message):
    """Tracker output for one frame. Boxes only meaningful when state == TRACKING."""

    stamp_ns: int
    seq: int
    request_id: int
    state: Annotated[str, OneOf(*TRACK_STATES)]
    score: float
    rect: RotatedRect | None
    bbox_xywh: Annotated[np.ndarray, Arr(F8, (4,))] | None
    outline_px: Annotated[np.ndarray, Arr(F4, (None, 2))] | None
    offset_px: Annotated[np.ndarray, Arr(F8, (2,))] | None  # target centre minus image centre
    offset_m: Annotated[np.ndarray, Arr(F8, (2,))] | None  # same on the ground, camera x/y axes
    reacquired: bool
    width: int
    height: int
    # the target minus the camera's nadir point on the ground, map (ENU) x/y axes, with the camera
    # attitude at capture (flight/telemetry nearest stamp_ns, calibration extrinsics) taken out;
    # None when vision has no attitude or no calibration. A tilted camera sees the ground off-axis:
    # at 30 m, 5 deg of pitch moves offset_m by 2.6 m; this does not.
    ground_offset_map_m: Annotated[np.ndarray, Arr(F8, (2,))] | None = None


@message("preview")
class Preview(Message):
    stamp_ns: int
    jpeg: bytes
    width: int
    height: int


@message("track_request")
class TrackRequest(Message):
    """Ask vision to track a candidate (by id from a candidates message) or a box; stop=True ends tracking."""

    stamp_ns: int
    request_id: int
    source: Annotated[str, OneOf("flight", "gcs", "test")]
    candidates_seq: int | None
    candidate_id: int | None
    bbox_xywh: Annotated[np.ndarray, Arr(F8, (4,))] | None
    stop: bool = False


GROUND_LOCK_STATES = ("LOCKED", "LOST")


@message("ground_lock_request")
class GroundLockRequest(Message):
    """Ask vision for the ground lock (`vision/ground_lock`) from its next frame on; stop=True ends it."""

    stamp_ns: int
    request_id: int
    source: Annotated[str, OneOf("flight", "gcs", "test")]
    stop: bool = False


@message("ground_lock")
class GroundLock(Message):
    """Where the camera is over level ground since the lock's anchor frame, from the images alone
    (services/vision/ground_lock.py). LOCKED: offset_h is (camera - the anchor frame's nadir
    point) in map x/y over the camera's height above the ground at this frame's capture (multiply
    by that height for metres); scale: the anchor's height over this frame's. A new anchor_seq
    starts a new chain (the old one broke). LOST: this frame did not register (`why`)."""

    stamp_ns: int  # capture time of the frame
    seq: int
    request_id: int
    state: Annotated[str, OneOf(*GROUND_LOCK_STATES)]
    anchor_seq: int
    anchor_stamp_ns: int | None
    offset_h: Annotated[np.ndarray, Arr(F8, (2,))] | None
    scale: float | None
    inliers: int
    keyframes: int
    why: str = ""

    def validate(self) -> None:
        _now_ok(self.stamp_ns)
        if self.state == "LOCKED" and (self.offset_h is None or self.scale is None or self.anchor_stamp_ns is None
                                       or not (np.isfinite(self.scale) and self.scale > 0)):
            raise SchemaError("ground_lock: LOCKED needs offset_h, a positive finite scale and anchor_stamp_ns")


# ---- mapping --------------------------------------------------------------------------------


@message("odometry")
class Odometry(Message):
    """Pose of `child_frame_id` (body) in `frame_id` (map), twist in map, 6x6 covariance of
    (x y z roll pitch yaw). `degenerate_axes` lists which of those the LiDAR did not constrain;
    `degenerate` is true when some axis was held neither by the LiDAR nor by an external pose
    (the autopilot prior): the pose is then dead reckoning on that axis."""

    stamp_ns: int
    frame_id: str
    child_frame_id: str
    position_m: Annotated[np.ndarray, Arr(F8, (3,))]
    quat_xyzw: Annotated[np.ndarray, Arr(F8, (4,))]
    velocity_mps: Annotated[np.ndarray, Arr(F8, (3,))]
    angular_velocity_radps: Annotated[np.ndarray, Arr(F8, (3,))]
    covariance: Annotated[np.ndarray, Arr(F8, (6, 6))]
    degenerate: bool
    degenerate_axes: list[str]
    n_features: int
    # The LiDAR lock (services/mapping/lidarlock.py), in FINAL: what to add to this pose's x/y to
    # be in the frame of the sweeps the site was chosen in (the autopilot's walk since then, as
    # the LiDAR sees it against them), and its standard deviation, filtered over the sweeps;
    # None when this sweep did not measure it (a value held between measurements would carry
    # the LIO's own error of then onto a pose that no longer has it)
    lock_offset_m: Annotated[np.ndarray, Arr(F8, (2,))] | None = None
    lock_std_m: float | None = None
    # which reference the offset is against: 0 the sweeps the site was chosen in; each later one
    # (the vehicle slow out of the first's reach) a new chain whose offsets start from zero there
    lock_chain: int | None = None

    def validate(self) -> None:
        n = float(np.linalg.norm(self.quat_xyzw))
        if abs(n - 1.0) > 1e-3:
            raise SchemaError(f"odometry.quat_xyzw: norm {n:.4f} is not 1")
        if self.lock_offset_m is not None and not (self.lock_std_m is not None and self.lock_std_m > 0):
            raise SchemaError("odometry: lock_offset_m needs a positive lock_std_m")
        if self.lock_chain is not None and self.lock_chain < 0:
            raise SchemaError(f"odometry: lock_chain {self.lock_chain} is negative")


@message("map_snapshot")
class MapSnapshot(Message):
    """Downsampled semantic map in the map frame: best label and its confidence per point."""

    stamp_ns: int
    voxel_size_m: float
    points: Annotated[np.ndarray, Arr(F4, ("N", 3))]
    labels: Annotated[np.ndarray, Arr("|u1", ("N",))]
    confidence: Annotated[np.ndarray, Arr(F4, ("N",))]


@message("landing_site")
class LandingSite(Message):
    position_m: Annotated[np.ndarray, Arr(F8, (3,))]
    class_id: int
    score: float
    sigma_z_m: float
    slope_rad: float
    torque_nm: float
    yaw_rad: float
    n_points: int
    edge_distance_m: float
    # the highest mapped point (map z) in the corridor from LandingSites.transit_from_m to this
    # site; None when the corridor is not mapped well enough to say (services/mapping/transit.py)
    transit_top_m: float | None = None


@message("landing_sites", 3)
class LandingSites(Message):
    """Top sites, best first; and the re-test of the site flight is landing on (its FlightState
    target), whatever its rank: `target` is None with `target_reason` when it no longer passes."""

    stamp_ns: int
    map_stamp_ns: int
    sites: list[LandingSite]
    rejected: dict[str, int]
    no_site_reason: str | None
    n_map_points: int
    target_query_m: Annotated[np.ndarray, Arr(F8, (3,))] | None = None  # the FlightState target tested
    target: LandingSite | None = None  # the passing candidate nearest the target (itself when it passes)
    target_reason: str | None = None  # the test the target itself failed; None when it passes
    transit_from_m: Annotated[np.ndarray, Arr(F8, (3,))] | None = None  # where the corridors start (the vehicle)


@message("hazard")
class Hazard(Message):
    """Something new standing on the site flight is landing on (its FlightState target), or on
    one it gave up within the last few seconds (mapping's hazards.linger_s), seen in one LiDAR
    sweep: the mission aborts when it is within its clear radius of its own site, and remembers
    every sighting (where a walker heads)."""

    stamp_ns: int  # the sweep's
    kind: Annotated[str, OneOf("person", "vehicle", "obstacle")]
    position_m: Annotated[np.ndarray, Arr(F8, (3,))]  # map frame
    radius_m: float
    n_points: int
    site_m: Annotated[np.ndarray, Arr(F8, (3,))]  # the site it was found on (the target, or one given up)

    def validate(self) -> None:
        _now_ok(self.stamp_ns)
        if not (np.isfinite(self.radius_m) and self.radius_m >= 0 and self.n_points >= 0):
            raise SchemaError(f"hazard: radius {self.radius_m}, n_points {self.n_points} out of range")


# ---- flight ---------------------------------------------------------------------------------


@message("flight_state", 2)
class FlightState(Message):
    stamp_ns: int
    phase: Annotated[str, OneOf(*PHASES)]
    previous_phase: Annotated[str, OneOf(*PHASES)] | None
    reason: str
    phase_time_s: float
    mission_time_s: float
    target_m: Annotated[np.ndarray, Arr(F8, (3,))] | None
    awaiting_approval: bool = False
    target_class_id: int | None = None  # terrain class of the target site (FINAL, SELECT)
    # FINAL: the ground lock's correction of the autopilot's estimate (map x/y, m; None: no lock)
    lock_correction_m: Annotated[np.ndarray, Arr(F8, (2,))] | None = None


@message("telemetry")
class Telemetry(Message):
    """The autopilot's own estimate, converted to the map frame (ENU, z up) by the adapter."""

    stamp_ns: int
    position_m: Annotated[np.ndarray, Arr(F8, (3,))]
    velocity_mps: Annotated[np.ndarray, Arr(F8, (3,))]
    quat_xyzw: Annotated[np.ndarray, Arr(F8, (4,))]
    armed: bool
    in_air: bool
    landed_state: Annotated[str, OneOf(*LANDED_STATES)]
    flight_mode: str
    battery_remaining: float | None  # 0..1
    latitude_deg: Annotated[float, NonFinite]
    longitude_deg: Annotated[float, NonFinite]
    altitude_amsl_m: Annotated[float, NonFinite]
    # when quat_xyzw was received (its own stream; stamp_ns is the position's); None: stamp_ns.
    # Vision rectifies the ground lock's images with it: 50 ms off is 0.5 deg in a gusty descent
    attitude_stamp_ns: int | None = None


# ---- ground station and health ---------------------------------------------------------------


@message("operator_command")
class OperatorCommand(Message):
    stamp_ns: int
    command: Annotated[str, OneOf(*COMMANDS)]
    operator: str
    request_id: int


@message("health")
class Health(Message):
    """Service status at 1 Hz: per-topic rates (Hz), drop counters per kind, last error."""

    stamp_ns: int
    service: str
    state: Annotated[str, OneOf("starting", "ok", "degraded", "error", "stopping")]
    uptime_s: float
    rates_hz: dict[str, float]
    counters: dict[str, int]
    drops: dict[str, int]
    last_error: str | None
    pid: int
    host: str


# ---- simulator ground truth (sim/**, never read by onboard services) -------------------------


@message("sim_truth")
class SimTruth(Message):
    stamp_ns: int
    position_m: Annotated[np.ndarray, Arr(F8, (3,))]
    velocity_mps: Annotated[np.ndarray, Arr(F8, (3,))]
    quat_xyzw: Annotated[np.ndarray, Arr(F8, (4,))]
    angular_velocity_radps: Annotated[np.ndarray, Arr(F8, (3,))]


@message("sim_touchdown")
class SimTouchdown(Message):
    stamp_ns: int
    position_m: Annotated[np.ndarray, Arr(F8, (3,))]
    tilt_rad: float
    vertical_speed_mps: float
    safe: bool
    reason: str


@message("sim_walker")
class SimWalker(Message):
    """Simulator only: a person who starts walking `path_m` (map frame, m) `start_in_s` after
    the simulator receives this, once, at `speed_mps`, and then stands at its end. How a test
    or evaluation sends someone into the site the vehicle is landing on."""

    stamp_ns: int
    path_m: Annotated[np.ndarray, Arr(F8, ("N", 2))]
    speed_mps: float
    start_in_s: float = 0.0
    height_m: float = 1.75

    def validate(self) -> None:
        _now_ok(self.stamp_ns)
        if self.path_m.shape[0] < 2 or not np.all(np.isfinite(self.path_m)):
            raise SchemaError("sim_walker.path_m: need at least 2 finite points")
        if not (0.0 < self.speed_mps <= 20.0 and 0.0 <= self.start_in_s <= 3600.0 and 0.3 < self.height_m <= 2.5):
            raise SchemaError(f"sim_walker: speed {self.speed_mps}, start_in {self.start_in_s}, height "
                              f"{self.height_m} out of range")
