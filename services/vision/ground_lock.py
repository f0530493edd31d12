"""The ground lock: where the camera is over the ground, from the images alone, in FINAL.

Why: over a featureless pad no LiDAR feature fixes x/y, so the mission flies the last metres on
the autopilot's estimate, which walks like GNSS (the simulator's 0.02 m/sqrt(s) per axis moved
the touchdown 0.10 m on average over the ~20 s descent). The ground under a down-looking camera
has texture at every height, and between two views of level ground the image moves by a
similarity: scale = the ratio of the heights, translation = the camera's horizontal motion over
its height. The lock measures that against a keyframe, so the camera's motion since the lock
began is known in units of its height; the flight service multiplies by the height it knows
(LIO, above the site) and corrects the walk.

How, per frame (`GroundLock.update`):
1. rectify: the image is warped (and undistorted) into a virtual camera with the same
   intrinsics looking straight down, image x along map east, image y along map south (the
   attitude at capture from telemetry, the mount from the calibration), so only scale and shift
   are left between two views of level ground;
2. ORB corners and descriptors in the rectified image (inside the warped image's valid area);
3. cross-checked Hamming matches to the keyframe, and a similarity (scale, rotation, shift about
   the principal point) fitted by RANSAC; the rotation left is what the attitude did not take
   out and must stay small;
4. the keyframe's nadir point appears at the principal point plus the shift T, so the camera
   is (-T_x / f_x, T_y / f_y) of its own height east and north of it (`offset_h` is that,
   chained through the keyframes to the anchor's nadir point);
5. a new keyframe is taken when the scale or shift grows (the view changes while descending);
   its offset to the anchor is carried. After `reanchor_after` failed frames the chain is
   broken and the next good frame anchors a new chain (`anchor_seq` counts them).

Frames: map ENU (z up); camera optical (x right, y down, z forward). Units: offsets are
dimensionless (metres per metre of height), scales are anchor height over current height.
Pure: images and rotations in, numbers out; no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

# the virtual nadir camera: its x along map east, y along map south, z down
R_MAP_NADIR = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])


@dataclass(frozen=True)
class GroundLockSettings:
    features: int = 800  # ORB corners per frame
    fast_threshold: int = 2  # low: a concrete pad from 6 m has a grey-level spread of 7 (after the blur)
    ransac_px: float = 1.5
    min_inliers: int = 20  # 15 let wrong fits through on aliased grass from 7 m (closed loop)
    min_inlier_fraction: float = 0.2
    max_rotation_deg: float = 6.0  # rotation left after the attitude is taken out
    max_scale_step: float = 1.6  # a frame this much closer or farther than its keyframe is refused
    rekey_scale: float = 1.25  # new keyframe when the height changed this much ...
    rekey_shift: float = 0.15  # ... or the camera moved this many heights ...
    rekey_inliers: int = 20  # ... or the matches thin out below this (every frame a keyframe adds up errors)
    reanchor_after: int = 10  # failed frames in a row: the chain is broken, anchor anew
    border_px: int = 8  # corners this close to the warped image's edge are not used
    blur_sigma_px: float = 1.0  # Gaussian blur before the corners: pixel noise and aliased grain (0: none)

    def __post_init__(self) -> None:
        if not (self.features >= 50 and self.min_inliers >= 4 and self.ransac_px > 0 and self.rekey_scale > 1.0
                and self.max_scale_step > self.rekey_scale and self.rekey_shift > 0 and self.reanchor_after >= 1
                and 0 <= self.min_inlier_fraction < 1 and self.max_rotation_deg > 0 and self.border_px >= 0):
            raise ValueError(f"ground lock settings out of range: {self}")


@dataclass(frozen=True)
class GroundLockResult:
    """One frame. state "LOCKED": offset_h (2,) is (camera - anchor nadir point) in map x/y over
    the camera's height now; scale: anchor height over height now. "LOST": this frame could not
    be registered (`why`); offset_h and scale are None."""

    state: str
    anchor_seq: int
    anchor_stamp_ns: int | None
    offset_h: np.ndarray | None = None
    scale: float | None = None
    inliers: int = 0
    keyframes: int = 0
    why: str = ""


@dataclass
class _Keyframe:
    pts: np.ndarray  # (N,2) float32, rectified pixels minus the principal point
    des: np.ndarray  # (N,32) uint8
    offset_h: np.ndarray  # its camera (its nadir point) to the anchor's, over its own height
    scale: float  # anchor height over its height


class GroundLock:
    """Keyframe-chained registration of rectified down-looking views (see the module text).

    K: (3,3) intrinsics; D: (5,) plumb_bob distortion or None; size: (width, height) pixels."""

    def __init__(self, K, size: tuple[int, int], D=None, settings: GroundLockSettings | None = None) -> None:
        self.K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        self.D = np.zeros(5) if D is None else np.asarray(D, dtype=np.float64).ravel()
        self.size = (int(size[0]), int(size[1]))
        self.s = settings or GroundLockSettings()
        self._orb = cv2.ORB_create(self.s.features, fastThreshold=self.s.fast_threshold)
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
        self._c = np.array([self.K[0, 2], self.K[1, 2]], np.float32)
        self._full = np.full((self.size[1], self.size[0]), 255, np.uint8)
        self.reset()

    def reset(self) -> None:
        self.anchor_seq = 0
        self.anchor_stamp_ns: int | None = None
        self._kf: _Keyframe | None = None
        self._keyframes = 0
        self._fails = 0

    # ---- steps ------------------------------------------------------------------------------

    def rectify(self, image: np.ndarray, R_map_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(grey rectified image, valid mask) in the virtual nadir camera."""
        if image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        R = R_MAP_NADIR.T @ np.asarray(R_map_camera, dtype=np.float64)  # camera -> nadir camera
        m1, m2 = cv2.initUndistortRectifyMap(self.K, self.D, R, self.K, self.size, cv2.CV_32FC1)
        img = cv2.remap(image, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        valid = cv2.remap(self._full, m1, m2, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        if self.s.blur_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.s.blur_sigma_px)
        if self.s.border_px:
            valid = cv2.erode(valid, np.ones((2 * self.s.border_px + 1,) * 2, np.uint8))
        return img, valid

    def _features(self, img: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        kps, des = self._orb.detectAndCompute(img, valid)
        if des is None or len(kps) < self.s.min_inliers:
            return None
        return np.float32([k.pt for k in kps]) - self._c, des

    def _register(self, pts: np.ndarray, des: np.ndarray) -> tuple[np.ndarray, int, str]:
        """(2x3 similarity keyframe -> frame about the principal point, inliers, why-not)."""
        kf = self._kf
        matches = self._matcher.match(kf.des, des)
        if len(matches) < self.s.min_inliers:
            return None, 0, "few_matches"
        a = kf.pts[[m.queryIdx for m in matches]]
        b = pts[[m.trainIdx for m in matches]]
        A, inl = cv2.estimateAffinePartial2D(a, b, method=cv2.RANSAC, ransacReprojThreshold=self.s.ransac_px,
                                             maxIters=2000, confidence=0.995, refineIters=20)
        if A is None or inl is None:
            return None, 0, "no_fit"
        n = int(inl.sum())
        if n < self.s.min_inliers or n < self.s.min_inlier_fraction * len(matches):
            return None, n, "few_inliers"
        return A, n, ""

    def update(self, image: np.ndarray, R_map_camera: np.ndarray, stamp_ns: int) -> GroundLockResult:
        """Register one frame (RGB or grey, the camera's own pixels) taken with camera attitude
        R_map_camera (3,3) at stamp_ns."""
        R = np.asarray(R_map_camera, dtype=np.float64)
        if image is None or image.shape[:2] != (self.size[1], self.size[0]) or R.shape != (3, 3) \
                or not np.isfinite(R).all():
            return self.lost("bad_input")
        if R[2, 2] > -math.cos(math.radians(45.0)):  # the optical axis more than 45 deg off straight down
            return self.lost("not_looking_down")
        img, valid = self.rectify(image, R)
        feats = self._features(img, valid)
        if feats is None:
            return self.lost("no_texture")
        pts, des = feats
        if self._kf is None:
            self.anchor_seq += 1
            self.anchor_stamp_ns = int(stamp_ns)
            self._kf = _Keyframe(pts, des, np.zeros(2), 1.0)
            self._keyframes, self._fails = 1, 0
            return GroundLockResult("LOCKED", self.anchor_seq, self.anchor_stamp_ns, np.zeros(2), 1.0,
                                    len(pts), 1)
        A, n, why = self._register(pts, des)
        if A is None:
            return self.lost(why)
        s = float(math.hypot(A[0, 0], A[1, 0]))
        rot = math.degrees(math.atan2(A[1, 0], A[0, 0]))
        if not (1.0 / self.s.max_scale_step <= s <= self.s.max_scale_step):
            return self.lost("scale_jump")
        if abs(rot) > self.s.max_rotation_deg:
            return self.lost("rotation")
        q = np.array([-A[0, 2] / self.K[0, 0], A[1, 2] / self.K[1, 1]])  # camera - keyframe nadir, over height
        kf = self._kf
        offset = q + kf.offset_h * s
        scale = kf.scale * s
        self._fails = 0
        if s > self.s.rekey_scale or s < 1.0 / self.s.rekey_scale or float(np.linalg.norm(q)) > self.s.rekey_shift \
                or n < self.s.rekey_inliers:
            self._kf = _Keyframe(pts, des, offset.copy(), scale)
            self._keyframes += 1
        return GroundLockResult("LOCKED", self.anchor_seq, self.anchor_stamp_ns, offset, scale, n, self._keyframes)

    def lost(self, why: str) -> GroundLockResult:
        """A frame that was not registered (counted towards breaking the chain)."""
        self._fails += 1
        if self._kf is not None and self._fails >= self.s.reanchor_after:
            self._kf = None  # the chain is broken: the next good frame anchors anew
        return GroundLockResult("LOST", self.anchor_seq, self.anchor_stamp_ns, why=why, keyframes=self._keyframes)
