"""Camera sources behind one interface, chosen by `type` in the config.

- `zenoh`: frames from `sensors/camera/image` (the simulator, a replay or a camera driver on
  another process): the same code path for all three.
- `opencv`: a V4L2/UVC device or a video file through cv2.VideoCapture.
- `realsense`: an Intel RealSense colour stream through pyrealsense2 (optional extra).

Every source keeps only the newest frame: a slow consumer drops old frames (counted), it
never queues them. Empty, corrupt or wrong-size frames are dropped and counted.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Annotated, Literal, Protocol, Union

import cv2
import numpy as np
from pydantic import Field

from services.runtime import Latest, StrictModel
from services.runtime.bus import Bus
from services.runtime.stats import Stats
from shared_schema.keys import CAMERA_IMAGE
from shared_schema.messages import CameraImage, CameraInfo

log = logging.getLogger(__name__)


@dataclass
class Frame:
    """One RGB frame: image_rgb (H,W,3) uint8; stamp_ns capture time; info its intrinsics."""

    stamp_ns: int
    seq: int
    image_rgb: np.ndarray
    info: CameraInfo


class CameraSource(Protocol):
    def start(self, bus: Bus) -> None: ...
    def read(self, timeout_s: float) -> Frame | None: ...
    @property
    def dropped(self) -> int: ...
    def close(self) -> None: ...


class ZenohCameraConfig(StrictModel):
    type: Literal["zenoh"] = "zenoh"


class OpenCVCameraConfig(StrictModel):
    type: Literal["opencv"] = "opencv"
    device: str = "/dev/video0"  # a device path, an index ("0") or a video file
    width: int = 848
    height: int = 480
    fps: float = 30.0
    # intrinsics of the device at this size (fx, fy, cx, cy) and OpenCV distortion
    intrinsics: tuple[float, float, float, float] = (615.0, 615.0, 424.0, 240.0)
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)


class RealSenseCameraConfig(StrictModel):
    type: Literal["realsense"] = "realsense"
    width: int = 848
    height: int = 480
    fps: int = 30
    serial: str | None = None


CameraConfig = Annotated[Union[ZenohCameraConfig, OpenCVCameraConfig, RealSenseCameraConfig],
                         Field(discriminator="type")]


def _check_frame(img: np.ndarray | None, info: CameraInfo) -> str | None:
    """Reason to drop the frame, or None when it is usable."""
    if img is None or img.size == 0:
        return "empty_frame"
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        return "bad_frame_format"
    if img.shape[:2] != (info.height, info.width):
        return "wrong_frame_size"
    return None


class ZenohCameraSource:
    def __init__(self, cfg: ZenohCameraConfig, stats: Stats) -> None:
        self._slot: Latest[CameraImage] = Latest()
        self._stats = stats

    def start(self, bus: Bus) -> None:
        bus.subscribe(CAMERA_IMAGE, self._slot.put)

    @property
    def dropped(self) -> int:
        return self._slot.dropped

    def read(self, timeout_s: float) -> Frame | None:
        msg = self._slot.take(timeout_s)
        if msg is None:
            return None
        if msg.encoding == "jpeg":
            buf = np.frombuffer(msg.jpeg, np.uint8)
            bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
            img = None if bgr is None else cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            if img is None:
                self._stats.drop("corrupt_frame", f"seq {msg.seq}: JPEG did not decode")
                return None
        elif msg.encoding == "mono8":
            img = np.repeat(msg.data, 3, axis=2)
        else:
            img = msg.data
        why = _check_frame(img, msg.info)
        if why:
            self._stats.drop(why, f"seq {msg.seq}: {None if img is None else img.shape}")
            return None
        return Frame(msg.stamp_ns, msg.seq, img, msg.info)

    def close(self) -> None:
        pass


class _ThreadedSource:
    """Grabs frames on its own thread; `read` hands out the newest."""

    def __init__(self, info: CameraInfo, stats: Stats) -> None:
        self.info, self._stats = info, stats
        self._slot: Latest[Frame] = Latest()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._seq = 0

    @property
    def dropped(self) -> int:
        return self._slot.dropped

    def _grab(self) -> np.ndarray | None:  # pragma: no cover - hardware
        raise NotImplementedError

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                img = self._grab()
            except Exception as e:  # a driver error is counted and retried
                self._stats.drop("camera_error", repr(e))
                time.sleep(0.1)
                continue
            stamp = time.time_ns()
            why = _check_frame(img, self.info)
            if why:
                self._stats.drop(why)
                time.sleep(0.01)
                continue
            self._seq += 1
            self._slot.put(Frame(stamp, self._seq, img, self.info))

    def start(self, bus: Bus) -> None:
        self._thread = threading.Thread(target=self._loop, name="camera", daemon=True)
        self._thread.start()

    def read(self, timeout_s: float) -> Frame | None:
        return self._slot.take(timeout_s)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)


class OpenCVCameraSource(_ThreadedSource):
    def __init__(self, cfg: OpenCVCameraConfig, stats: Stats) -> None:
        fx, fy, cx, cy = cfg.intrinsics
        info = CameraInfo(cfg.width, cfg.height, np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]),
                          np.array(cfg.distortion, float), "camera")
        super().__init__(info, stats)
        dev = int(cfg.device) if cfg.device.isdigit() else cfg.device
        self._cap = cv2.VideoCapture(dev)
        if not self._cap.isOpened():
            raise ConnectionError(f"camera {cfg.device!r} could not be opened")
        self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, cfg.width)
        self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, cfg.height)
        self._cap.set(cv2.CAP_PROP_FPS, cfg.fps)

    def _grab(self) -> np.ndarray | None:  # pragma: no cover - hardware
        ok, bgr = self._cap.read()
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB) if ok and bgr is not None else None

    def close(self) -> None:
        super().close()
        self._cap.release()


class RealSenseCameraSource(_ThreadedSource):  # pragma: no cover - hardware
    def __init__(self, cfg: RealSenseCameraConfig, stats: Stats) -> None:
        try:
            import pyrealsense2 as rs
        except ImportError as e:
            raise ImportError("the realsense camera needs pyrealsense2: pip install '.[realsense]'") from e
        self._rs = rs
        self._pipe = rs.pipeline()
        conf = rs.config()
        if cfg.serial:
            conf.enable_device(cfg.serial)
        conf.enable_stream(rs.stream.color, cfg.width, cfg.height, rs.format.rgb8, cfg.fps)
        profile = self._pipe.start(conf)
        intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        info = CameraInfo(intr.width, intr.height,
                          np.array([[intr.fx, 0, intr.ppx], [0, intr.fy, intr.ppy], [0, 0, 1.0]]),
                          np.array(list(intr.coeffs)[:5], float), "camera")
        super().__init__(info, stats)

    def _grab(self) -> np.ndarray | None:
        frames = self._pipe.wait_for_frames(1000)
        color = frames.get_color_frame()
        return np.asanyarray(color.get_data()).copy() if color else None

    def close(self) -> None:
        super().close()
        self._pipe.stop()


def make_camera(cfg: ZenohCameraConfig | OpenCVCameraConfig | RealSenseCameraConfig, stats: Stats) -> CameraSource:
    if cfg.type == "zenoh":
        return ZenohCameraSource(cfg, stats)
    if cfg.type == "opencv":
        return OpenCVCameraSource(cfg, stats)
    return RealSenseCameraSource(cfg, stats)
