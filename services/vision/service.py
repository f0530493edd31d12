"""The vision service (vision host): camera -> segmentation -> candidates (+ tracking) -> bus.

Per frame, always the newest one (older frames are dropped and counted, never queued):
1. segment it (Fast-SCNN on onnxruntime) unless tracking is on and segmentation is not due;
2. publish `vision/mask` (zlib, lossless) and `vision/candidates` (connected landable regions);
3. when a `flight/track_request` started tracking, run the tracker and publish `vision/track`;
4. when a `flight/ground_lock_request` started the ground lock (FINAL), register the frame
   against its keyframe and publish `vision/ground_lock` (ground_lock.py), first, before 1-3;
5. now and then publish `vision/preview`, a small JPEG with the overlay.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from pydantic import Field, field_validator

from services.runtime import Bus, Cached, Fifo, Service, ServiceConfig, StrictModel
from services.runtime.calibration import load_calibration
from shared_schema import messages as msg
from shared_schema.classes import CLASSES, class_table_digest
from shared_schema.keys import (
    FLIGHT_GROUND_LOCK_REQUEST,
    FLIGHT_TELEMETRY,
    FLIGHT_TRACK_REQUEST,
    MAPPING_ODOMETRY,
    VISION_CANDIDATES,
    VISION_GROUND_LOCK,
    VISION_MASK,
    VISION_PREVIEW,
    VISION_TRACK,
)

from .camera import CameraConfig, Frame, ZenohCameraConfig, make_camera
from .candidates import Candidate, extract_candidates
from .ground import AttitudeHistory, ground_offset_map
from .ground_lock import GroundLock, GroundLockSettings
from .tracker import iou_xywh

log = logging.getLogger(__name__)

MODELS = Path(__file__).resolve().parent / "models"
PALETTE = np.array([c.rgb for c in CLASSES], np.uint8)


class SegmentationConfig(StrictModel):
    model: str = str(MODELS / "fastscnn_sim.onnx")
    providers: list[str] = Field(default_factory=lambda: ["TensorrtExecutionProvider", "CUDAExecutionProvider",
                                                          "CPUExecutionProvider"])
    intra_op_threads: int = Field(0, ge=0, le=64)
    inter_op_threads: int = Field(0, ge=0, le=64)
    rate_hz_while_tracking: float = Field(2.0, ge=0.0)
    min_area_px: int = Field(200, ge=1)
    max_candidates: int = Field(16, ge=1)
    # larger masks are searched for candidates at every s-th pixel (results in full-resolution
    # pixels): at 512x1024 the connected regions cost 4-11 ms, a quarter of the inference;
    # the simulator's 424x240 frames are under it
    candidates_max_pixels: int = Field(131_072, ge=1024)
    # candidate sets kept so that a track request naming (seq, id) finds its region: 30 frames
    # is 3 s of segmentation at 10 Hz, far above the request's round trip
    candidates_history: int = Field(30, ge=1, le=1000)


# The vision service's tracker settings over TrackerConfig's own defaults.
# lost_score: the shipped model's peak score is ~0.98 on the target and ~0.75 without it
# (validation pairs, model card), so a frame below 0.85 is not confident.
# min_class_fraction: the class check (TrackerConfig.min_class_fraction) reads the labels of the
# frames that are segmented while tracking (segmentation.rate_hz_while_tracking, 2 Hz): the
# shipped tracker's score stays ~0.97 on grass after a pad has left the view, and the check is
# what makes it LOST then (tests/services/vision/test_shipped_tracker.py). On by default since
# session 23 (30-trial evaluation with it, BENCHMARKS.md: 30/30 safe; it flapped LOST/re-detected
# on rough paving, whose labels it reads as another class); 0 turns it off.
TRACKER_DEFAULTS: dict[str, Any] = {"lost_score": 0.85, "min_class_fraction": 0.25}


class TrackerSettings(StrictModel):
    enabled: bool = True
    template_model: str = str(MODELS / "siammask_template.onnx")
    search_model: str = str(MODELS / "siammask_search.onnx")
    providers: list[str] = Field(default_factory=lambda: ["CUDAExecutionProvider", "CPUExecutionProvider"])
    intra_op_threads: int = Field(1, ge=0, le=64)
    # any other TrackerConfig field (lost_score, lost_frames, reacq_*...), checked at start; the
    # keys given replace those of TRACKER_DEFAULTS, the others keep their defaults
    options: dict[str, Any] = Field(default_factory=lambda: dict(TRACKER_DEFAULTS))

    @field_validator("options")
    @classmethod
    def _over_defaults(cls, v: dict[str, Any]) -> dict[str, Any]:
        return {**TRACKER_DEFAULTS, **v}


class GroundLockConfig(StrictModel):
    enabled: bool = True
    # any GroundLockSettings field (features, min_inliers, rekey_scale, ...), checked at start
    options: dict[str, Any] = Field(default_factory=dict)


class PreviewConfig(StrictModel):
    rate_hz: float = Field(2.0, ge=0.0, le=30.0)
    width: int = Field(320, ge=32, le=1920)
    jpeg_quality: int = Field(70, ge=10, le=100)


class VisionConfig(ServiceConfig):
    camera: CameraConfig = Field(default_factory=ZenohCameraConfig)
    segmentation: SegmentationConfig = Field(default_factory=SegmentationConfig)
    tracker: TrackerSettings = Field(default_factory=TrackerSettings)
    preview: PreviewConfig = Field(default_factory=PreviewConfig)
    # needs the calibration (below) and flight/telemetry's attitude
    ground_lock: GroundLockConfig = Field(default_factory=GroundLockConfig)
    # telemetry or odometry older than this gives no altitude (areas then stay in pixels)
    altitude_max_age_s: float = Field(1.0, gt=0)
    # extrinsics (deploy/calibration/*.toml, T_body_camera): with them and flight/telemetry's
    # attitude, tracks carry the tilt-free ground offset (ground_offset_map_m); None: they do not
    calibration: str | None = None
    attitude_max_gap_s: float = Field(0.2, gt=0)  # telemetry this far from a frame's stamp is not used


class CandidateHistory:
    """The candidate sets of the last few segmented frames, by frame seq.

    Candidate ids are ranks within one frame: id 0 of the next frame can be another region. A
    track request names (seq, id) from the candidates the requester saw; `resolve` finds that
    region and, when newer candidates exist, the same region in the newest frame (same class,
    best box overlap), so tracking starts on where the region is now.
    """

    def __init__(self, size: int, min_iou: float = 0.3):
        self._sets: deque[tuple[int, list[Candidate]]] = deque(maxlen=size)
        self.min_iou = min_iou

    def add(self, seq: int, cands: list[Candidate]) -> None:
        self._sets.append((seq, cands))

    @property
    def newest(self) -> list[Candidate]:
        """The newest frame's candidates (none before the first segmentation)."""
        return self._sets[-1][1] if self._sets else []

    def resolve(self, seq: int | None, cand_id: int) -> tuple[Candidate | None, str]:
        """(candidate, how): how is "current" (named in the newest set), "matched" (found in an
        older set and in the newest by overlap), "old_box" (older set only: its box as it was),
        or, with None, "stale_candidates" (that seq is no longer held) / "unknown_target"."""
        if not self._sets:
            return None, "unknown_target"
        newest_seq, newest = self._sets[-1]
        if seq is None or seq == newest_seq:  # no seq: the newest set, as a requester without one meant
            c = next((c for c in newest if c.id == cand_id), None)
            return (c, "current") if c is not None else (None, "unknown_target")
        old = next((cs for s, cs in self._sets if s == seq), None)
        if old is None:
            return None, "stale_candidates"
        c = next((c for c in old if c.id == cand_id), None)
        if c is None:
            return None, "unknown_target"
        same = [n for n in newest if n.class_index == c.class_index]
        if same:
            ious = iou_xywh(np.repeat([c.bbox_xywh], len(same), axis=0), [n.bbox_xywh for n in same])
            k = int(np.argmax(ious))
            if ious[k] >= self.min_iou:
                return same[k], "matched"
        return c, "old_box"


def candidate_message(c: Candidate) -> msg.Candidate:
    (cx, cy), (w, h), ang = c.rotated_rect
    return msg.Candidate(id=c.id, class_id=c.class_index, area_px=int(c.area_px), area_m2=c.area_m2,
                         centroid_px=np.asarray(c.centroid_px, float), bbox_xywh=np.asarray(c.bbox_xywh, np.int32),
                         rect=msg.RotatedRect(float(cx), float(cy), float(w), float(h), float(ang)),
                         compactness=float(c.compactness), score=float(c.score))


def track_message(res, frame: Frame, request_id: int, ground_offset_map_m=None) -> msg.Track:
    """A tracker result as `vision/track`; boxes only while TRACKING."""
    tracking = res.state == "TRACKING"
    rect = None
    if tracking and res.rotated_rect is not None:
        (cx, cy), (w, h), ang = res.rotated_rect
        rect = msg.RotatedRect(float(cx), float(cy), float(w), float(h), float(ang))

    def arr(v, dtype=float):
        return None if v is None or not tracking else np.asarray(v, dtype)

    return msg.Track(stamp_ns=frame.stamp_ns, seq=frame.seq, request_id=request_id,
                     state=res.state if res.state in msg.TRACK_STATES else "LOST", score=float(res.score),
                     rect=rect, bbox_xywh=arr(res.bbox_xywh), outline_px=arr(res.polygon_px, np.float32),
                     offset_px=arr(res.offset_px), offset_m=arr(res.offset_m), reacquired=bool(res.reacquired),
                     width=frame.info.width, height=frame.info.height,
                     ground_offset_map_m=arr(ground_offset_map_m))


def overlay(frame_rgb: np.ndarray, labels: np.ndarray, width: int, cands: list[Candidate] = (),
            track: msg.Track | None = None) -> np.ndarray:
    """Small RGB preview: the frame blended with the class colours, candidate boxes and the track."""
    h, w = labels.shape
    scale = width / w
    size = (width, max(1, int(round(h * scale))))
    small = cv2.resize(frame_rgb, size, interpolation=cv2.INTER_AREA)
    lab = cv2.resize(labels, size, interpolation=cv2.INTER_NEAREST)
    out = cv2.addWeighted(small, 0.55, PALETTE[lab], 0.45, 0.0)
    for c in cands[:5]:
        x, y, bw, bh = (np.asarray(c.bbox_xywh, float) * scale).astype(int)
        cv2.rectangle(out, (x, y), (x + bw, y + bh), (255, 255, 255), 1)
    if track is not None and track.state == "TRACKING" and track.rect is not None:
        r = track.rect
        pts = cv2.boxPoints(((r.cx * scale, r.cy * scale), (r.w * scale, r.h * scale), r.angle_deg))
        cv2.polylines(out, [pts.astype(np.int32)], True, (255, 0, 0), 2)
    return out


class VisionService(Service):
    name = "vision"
    config_class = VisionConfig
    step_timeout_s = 0.05

    def setup(self, bus: Bus) -> None:
        from .segmenter import Segmenter

        cfg: VisionConfig = self.config
        sc = cfg.segmentation
        # a missing or wrong model stops start-up here, with the segmenter's message
        self.segmenter = Segmenter(sc.model, providers=sc.providers, intra_op_threads=sc.intra_op_threads,
                                   inter_op_threads=sc.inter_op_threads)
        self.model_name = f"{Path(sc.model).name}@{self.segmenter.contract.model_version}"
        self.digest = class_table_digest()
        rng = self.segmenter.contract.view_range_m
        log.info("segmentation model %s, trained on views from %s", self.model_name,
                 f"{rng[0]:g}-{rng[1]:g} m" if rng else "unknown distances (masks carry no valid_depth_m)")
        self.tracker = self._make_tracker(cfg.tracker)
        self.camera = make_camera(cfg.camera, self.stats)
        self.camera.start(bus)
        self.pub_mask = bus.publisher(VISION_MASK)
        self.pub_cands = bus.publisher(VISION_CANDIDATES)
        self.pub_track = bus.publisher(VISION_TRACK)
        self.pub_preview = bus.publisher(VISION_PREVIEW)
        self.requests: Fifo[msg.TrackRequest] = Fifo(32)
        bus.subscribe(FLIGHT_TRACK_REQUEST, self.requests.put)
        self.telemetry: Cached[msg.Telemetry] = Cached()
        self.odometry: Cached[msg.Odometry] = Cached()
        self.R_body_camera = (load_calibration(cfg.calibration).matrix("T_body_camera")[:3, :3]
                              if cfg.calibration else None)
        self.attitude = AttitudeHistory()
        bus.subscribe(FLIGHT_TELEMETRY, self._on_telemetry)
        bus.subscribe(MAPPING_ODOMETRY, self.odometry.put)
        self.last_candidates: msg.Candidates | None = None
        self._cand_history = CandidateHistory(cfg.segmentation.candidates_history)
        self._last_seg_t = 0.0
        self._next_preview = 0.0
        self._reported_frame_drops = 0
        self.track_request: msg.TrackRequest | None = None
        self.last_track: msg.Track | None = None
        gl = cfg.ground_lock
        try:
            self.lock_settings = GroundLockSettings(**gl.options)
        except (TypeError, ValueError) as e:
            raise ValueError(f"ground_lock.options: {e}") from None
        self.lock_requests: Fifo[msg.GroundLockRequest] = Fifo(32)
        bus.subscribe(FLIGHT_GROUND_LOCK_REQUEST, self.lock_requests.put)
        self.pub_lock = bus.publisher(VISION_GROUND_LOCK)
        self.lock_request: msg.GroundLockRequest | None = None
        self.ground_lock: GroundLock | None = None

    def _make_tracker(self, tc: TrackerSettings):
        if not tc.enabled:
            return None
        from .tracker import SiamTracker, TrackerConfig

        # a missing or mismatched pair of models stops start-up with the tracker's message
        cfg = TrackerConfig.from_dict({"template_model": tc.template_model, "search_model": tc.search_model,
                                       "providers": list(tc.providers), "intra_op_threads": tc.intra_op_threads,
                                       **tc.options})
        return SiamTracker.from_config(cfg)

    def _on_telemetry(self, m: msg.Telemetry) -> None:  # bus callback: store only
        self.telemetry.put(m)
        try:
            self.attitude.add(m.attitude_stamp_ns if m.attitude_stamp_ns is not None else m.stamp_ns, m.quat_xyzw)
        except ValueError as e:
            self.stats.drop("telemetry_bad_attitude", str(e))

    def ground_offset(self, res, frame: Frame, altitude_m: float | None) -> np.ndarray | None:
        """The track centre's tilt-free ground offset (map x/y, m), or None (see Track)."""
        if (self.R_body_camera is None or altitude_m is None or res.state != "TRACKING"
                or getattr(res, "center_px", None) is None or frame.info.K is None):
            return None
        R_map_body = self.attitude.at(frame.stamp_ns, int(self.config.attitude_max_gap_s * 1e9))
        if R_map_body is None:
            self.stats.count("track_without_attitude")
            return None
        return ground_offset_map(res.center_px, frame.info.K, R_map_body @ self.R_body_camera, altitude_m)

    def altitude_m(self) -> float | None:
        """Height above the take-off ground: the autopilot's (robust: barometer and GNSS), else
        the LIO odometry's (which can be wrong while it is degenerate or lost)."""
        max_age = int(self.config.altitude_max_age_s * 1e9)
        for src in (self.telemetry, self.odometry):
            m = src.get(max_age)
            if m is not None and np.isfinite(m.position_m[2]) and m.position_m[2] > 0:
                return float(m.position_m[2])
        return None

    def step(self, timeout_s: float) -> None:
        self._handle_requests()
        frame = self.camera.read(timeout_s)
        self._count_frame_drops()
        if frame is None:
            return
        self.stats.count("frames")
        if self.lock_request is not None:
            self._ground_lock(frame)
        tracking = self.tracker is not None and self.track_request is not None
        now = time.monotonic()
        # while tracking or locked (FINAL: mapping fuses no masks from low down) segmentation runs
        # at its lower rate, so the tracker and the lock get every frame
        busy = tracking or self.lock_request is not None
        seg_due = not busy or (self.config.segmentation.rate_hz_while_tracking > 0 and
                                   now - self._last_seg_t >= 1.0 / self.config.segmentation.rate_hz_while_tracking)
        labels = None
        if seg_due:
            labels = self._segment(frame)
            self._last_seg_t = now
        if tracking:
            self._track(frame, labels)  # labels of this frame, or None when segmentation was not due
        if labels is not None and self.config.preview.rate_hz > 0 and now >= self._next_preview:
            self._preview(frame, labels)
            self._next_preview = now + 1.0 / self.config.preview.rate_hz

    def _count_frame_drops(self) -> None:
        d = self.camera.dropped
        if d > self._reported_frame_drops:
            # newest-frame policy: frames overwritten before we got to them
            self.stats.drop("stale_frame", n=d - self._reported_frame_drops)
            self._reported_frame_drops = d

    def _segment(self, frame: Frame) -> np.ndarray:
        labels = self.segmenter.segment(frame.image_rgb)
        self.pub_mask.put(msg.LabelMask.from_labels(labels, stamp_ns=frame.stamp_ns, seq=frame.seq, info=frame.info,
                                                    class_digest=self.digest, model=self.model_name,
                                                    valid_depth_m=self.segmenter.contract.view_range_m))
        alt = self.altitude_m()
        sc = self.config.segmentation
        cands = extract_candidates(labels, frame.info.K, alt if alt and alt > 0.5 else None,
                                   min_area_px=sc.min_area_px, max_candidates=sc.max_candidates,
                                   max_pixels=sc.candidates_max_pixels)
        self._cand_history.add(frame.seq, cands)
        self.last_candidates = msg.Candidates(stamp_ns=frame.stamp_ns, seq=frame.seq, width=frame.info.width,
                                              height=frame.info.height, altitude_m=alt,
                                              candidates=[candidate_message(c) for c in cands])
        self.pub_cands.put(self.last_candidates)
        self.stats.count("masks")
        return labels

    def _handle_requests(self) -> None:
        for req in self.lock_requests.drain():
            if req.stop:
                if self.lock_request is not None:
                    log.info("ground lock stopped by %s (request %d)", req.source, req.request_id)
                self.lock_request = None
            elif not self.config.ground_lock.enabled:
                self.stats.drop("ground_lock_disabled", f"request {req.request_id} from {req.source}")
            else:
                log.info("ground lock request %d from %s", req.request_id, req.source)
                self.lock_request, self.ground_lock = req, None  # anchored on the next frame
        for req in self.requests.drain():
            if req.stop:
                log.info("tracking stopped by %s (request %d)", req.source, req.request_id)
                self.track_request = None
                if self.tracker is not None:
                    self.tracker.reset()
                continue
            self._pending = req
            self.track_request = req
            self._initialised = False
            log.info("track request %d from %s: candidate %s box %s", req.request_id, req.source,
                     req.candidate_id, None if req.bbox_xywh is None else req.bbox_xywh.tolist())

    def _request_target(self, req: msg.TrackRequest) -> tuple[np.ndarray, int | None] | None:
        """The box to start on and the target's class (None: unknown), or None (dropped, counted).

        A candidate (seq, id) comes first: its region as it is in the newest candidates, with its
        class for the tracker's class check. The request's box is the fallback (the candidates of
        that seq no longer held), and the whole request when it names no candidate (an operator's
        box)."""
        if req.candidate_id is not None:
            found, how = self._cand_history.resolve(req.candidates_seq, req.candidate_id)
            if found is not None:
                if how != "current":
                    self.stats.count(f"track_request_{how}")
                return np.asarray(found.bbox_xywh, float), found.class_index
            detail = f"request {req.request_id}: candidate {req.candidate_id} of seq {req.candidates_seq}"
            if req.bbox_xywh is None:
                self.stats.drop(f"track_request_{how}", detail)
                return None
            self.stats.drop(f"track_request_box_only_{how}", detail + " (its box, no class)")
        if req.bbox_xywh is not None:
            return np.asarray(req.bbox_xywh, float), None
        self.stats.drop("track_request_unknown_target", f"request {req.request_id}: neither box nor id")
        return None

    def _track(self, frame: Frame, labels: np.ndarray | None) -> None:
        req = self.track_request
        alt = self.altitude_m()
        K = frame.info.K
        if not self._initialised:
            target = self._request_target(req)
            if target is None:
                self.track_request = None
                return
            box, cls = target
            res = self.tracker.init(frame.image_rgb, box, class_index=cls, altitude_m=alt, K=K)
            self._initialised = True
        else:
            res = self.tracker.track(frame.image_rgb, candidates=self._cand_history.newest, K=K, altitude_m=alt, labels=labels)
        self.last_track = track_message(res, frame, req.request_id, self.ground_offset(res, frame, alt))
        self.pub_track.put(self.last_track)
        self.stats.count("tracks")
        if res.reacquired:
            log.info("target re-acquired (candidate %s)", res.candidate_id)

    def _ground_lock(self, frame: Frame) -> None:
        req = self.lock_request
        info = frame.info
        gl = self.ground_lock
        if gl is None or gl.size != (info.width, info.height):
            gl = self.ground_lock = GroundLock(info.K, (info.width, info.height), info.dist, self.lock_settings)
        R_map_body = None
        if self.R_body_camera is None:
            res = gl.lost("no_calibration")
        else:
            R_map_body = self.attitude.interpolated(frame.stamp_ns, int(self.config.attitude_max_gap_s * 1e9))
            res = gl.lost("no_attitude") if R_map_body is None else \
                gl.update(frame.image_rgb, R_map_body @ self.R_body_camera, frame.stamp_ns)
        self.stats.count("ground_lock_" + res.state.lower())
        if res.state != "LOCKED":
            self.stats.count(f"ground_lock_lost_{res.why}")
        self.pub_lock.put(msg.GroundLock(
            stamp_ns=frame.stamp_ns, seq=frame.seq, request_id=req.request_id, state=res.state,
            anchor_seq=res.anchor_seq, anchor_stamp_ns=res.anchor_stamp_ns, offset_h=res.offset_h,
            scale=res.scale, inliers=res.inliers, keyframes=res.keyframes, why=res.why))

    def _preview(self, frame: Frame, labels: np.ndarray) -> None:
        pc = self.config.preview
        img = overlay(frame.image_rgb, labels, pc.width, self._cand_history.newest, self.last_track)
        ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, pc.jpeg_quality])
        if ok:
            self.pub_preview.put(msg.Preview(stamp_ns=frame.stamp_ns, jpeg=jpg.tobytes(), width=img.shape[1],
                                             height=img.shape[0]))

    def teardown(self) -> None:
        cam = getattr(self, "camera", None)
        if cam is not None:
            cam.close()
