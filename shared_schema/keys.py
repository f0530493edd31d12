"""Key expressions, built from a vehicle prefix; services never write key strings by hand.

Every onboard key lives under `uav/<vehicle_id>/`. `Topic` ties a key suffix to the message
type that travels on it, so the typed publisher and subscriber can check both ends.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from . import messages as m
from .codec import Message

_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


@dataclass(frozen=True)
class Topic:
    suffix: str
    msg: type[Message]


CAMERA_IMAGE = Topic("sensors/camera/image", m.CameraImage)
LIDAR_POINTS = Topic("sensors/lidar/points", m.PointCloud)
IMU = Topic("sensors/imu", m.ImuBatch)
VISION_MASK = Topic("vision/mask", m.LabelMask)
VISION_CANDIDATES = Topic("vision/candidates", m.Candidates)
VISION_TRACK = Topic("vision/track", m.Track)
VISION_PREVIEW = Topic("vision/preview", m.Preview)
MAPPING_ODOMETRY = Topic("mapping/odometry", m.Odometry)
MAPPING_MAP = Topic("mapping/map", m.MapSnapshot)
MAPPING_SITES = Topic("mapping/landing_sites", m.LandingSites)
MAPPING_HAZARDS = Topic("mapping/hazards", m.Hazard)
FLIGHT_STATE = Topic("flight/state", m.FlightState)
FLIGHT_TELEMETRY = Topic("flight/telemetry", m.Telemetry)
FLIGHT_TRACK_REQUEST = Topic("flight/track_request", m.TrackRequest)
FLIGHT_GROUND_LOCK_REQUEST = Topic("flight/ground_lock_request", m.GroundLockRequest)
VISION_GROUND_LOCK = Topic("vision/ground_lock", m.GroundLock)
SIM_TRUTH = Topic("sim/truth", m.SimTruth)
SIM_TOUCHDOWN = Topic("sim/touchdown", m.SimTouchdown)
SIM_WALKER = Topic("sim/walker", m.SimWalker)  # to the simulator: send a person walking

TOPICS: tuple[Topic, ...] = (
    CAMERA_IMAGE, LIDAR_POINTS, IMU, VISION_MASK, VISION_CANDIDATES, VISION_TRACK, VISION_PREVIEW,
    MAPPING_ODOMETRY, MAPPING_MAP, MAPPING_SITES, MAPPING_HAZARDS, FLIGHT_STATE, FLIGHT_TELEMETRY,
    FLIGHT_TRACK_REQUEST, FLIGHT_GROUND_LOCK_REQUEST, VISION_GROUND_LOCK, SIM_TRUTH, SIM_TOUCHDOWN, SIM_WALKER,
)


def _check_name(kind: str, value: str) -> str:
    if not _ID.match(value):
        raise ValueError(f"{kind} {value!r} must be 1-64 characters of A-Z a-z 0-9 _ -")
    return value


class Keys:
    """Key expressions of one vehicle."""

    def __init__(self, vehicle_id: str) -> None:
        self.vehicle_id = _check_name("vehicle_id", vehicle_id)
        self.prefix = f"uav/{vehicle_id}"

    def topic(self, topic: Topic) -> str:
        return f"{self.prefix}/{topic.suffix}"

    def gcs_command(self, command: str = "**") -> str:
        """Operator commands; the only keys a ground station may write."""
        return f"{self.prefix}/gcs/command/{command}"

    def health(self, service: str = "*") -> str:
        return f"{self.prefix}/health/{service if service == '*' else _check_name('service', service)}"

    def alive(self, service: str = "*") -> str:
        return f"{self.prefix}/alive/{service if service == '*' else _check_name('service', service)}"

    def gcs_alive(self, station: str = "*") -> str:
        """A ground station's liveliness token (the only token a ground station may declare)."""
        return f"{self.prefix}/gcs/alive/{station if station == '*' else _check_name('station', station)}"

    def sim(self, rest: str = "**") -> str:
        return f"{self.prefix}/sim/{rest}"

    def all(self) -> str:
        return f"{self.prefix}/**"

    def service_of_alive_key(self, key: str) -> str | None:
        """`uav/<id>/alive/<service>` -> service, else None."""
        head = f"{self.prefix}/alive/"
        return key[len(head):] if key.startswith(head) and "/" not in key[len(head):] else None

    def station_of_gcs_alive_key(self, key: str) -> str | None:
        """`uav/<id>/gcs/alive/<station>` -> station, else None."""
        head = f"{self.prefix}/gcs/alive/"
        return key[len(head):] if key.startswith(head) and "/" not in key[len(head):] else None
