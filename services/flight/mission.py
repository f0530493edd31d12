"""The landing mission as a pure state machine: events in, commands out.

No I/O, no clock: every event carries ``now_s`` (monotonic seconds, float) and the mission's
clock is the latest of those. The service shell feeds bus and vehicle events to
:meth:`Mission.handle` and executes the returned commands (vehicle commands through the
MAVSDK adapter, track requests on ``flight/track_request``, phase changes on ``flight/state``).

Frames: ``map`` (ENU, z up) everywhere. Two sources of position live in that frame:
the autopilot's estimate (``Telemetry``, used for takeoff, search, approach and map holds) and
LiDAR-inertial odometry (``Odometry``, the frame the landing sites are in, used in FINAL).
FINAL therefore flies with velocity commands from the odometry error (an outer position loop
here), so an offset between the two frames' origins does not matter. Heights are above the
home ground (first landed telemetry) except in FINAL, where they are above the site.

Phases (``shared_schema.messages.PHASES``)::

    PREFLIGHT -> TAKEOFF -> SEARCH -> APPROACH -> MAP -> SELECT -> FINAL -> LANDED -> DISARMED
    (airborne at start: PREFLIGHT -> SEARCH)

plus HOLD (failsafes and operator hold; resumes the phase it interrupted), ABORTED (climb away
from a rejected site or after an operator abort), RETURN (return to launch) and FAILED.

Failsafes: vision gone -> HOLD, then climb and search again; mapping gone -> HOLD, then land in
place or return (``mapping_lost_action``); track LOST -> HOLD until TRACKING again (then
APPROACH resumes), else search elsewhere; no site in time -> search elsewhere, after
``max_search_rounds`` return; autopilot link lost -> report and send nothing to the vehicle;
battery low -> land at the best known site now (or in place), and if that site fails, the next
usable one or home (no new search); operator commands
(``shared_schema.messages.COMMANDS``). Every phase has a timeout in the config.

Below ``land_handover_height_m`` FINAL is committed (no abort): by default the mission keeps
steering onto the site under offboard until the autopilot's land detector reports ``landed``
(``touchdown = "offboard"``); a Land command (``touchdown = "autopilot"``, the fallbacks, a landing
in place) hands the touchdown to the autopilot (PX4 land mode), and the mission watches
telemetry for ``landed``.
"""

from __future__ import annotations

import bisect
import dataclasses
import logging
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence, Union

import numpy as np

from shared_schema.classes import LANDING_PRIORITY, priority_rank
from shared_schema.messages import COMMANDS, PHASES, TRACK_STATES

from .geometry import camera_offset_to_map, clip_norm, clip_velocity_map, segment_distance

logger = logging.getLogger(__name__)

PREFLIGHT, TAKEOFF, SEARCH, APPROACH, MAP, SELECT, FINAL = PHASES[:7]
HOLD, RETURN, LANDED, DISARMED, ABORTED, FAILED = PHASES[7:]
TERMINAL = frozenset({DISARMED, FAILED})
# Phases in which a lost service interrupts the mission (HOLD); elsewhere it is only recorded.
ACTIVE = frozenset({SEARCH, APPROACH, MAP, SELECT, FINAL})

SEARCH_PATTERNS = ("expanding_square", "lawnmower")
MAPPING_LOST_ACTIONS = ("land", "return")
GCS_LOST_ACTIONS = ("continue", "return")
FINAL_POSITIONS = ("held_offset", "lio")
TOUCHDOWNS = ("offboard", "autopilot")
HAZARD_KINDS = ("person", "vehicle", "obstacle")
CUT_BY_EDGE = "is cut by the image edge"  # _span: a candidate box touching the image border


class MissionConfigError(ValueError):
    """A mission config value that cannot be used (named in the message)."""


class MissionInputError(ValueError):
    """An event the mission cannot use (wrong type, non-finite values)."""


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MissionConfig:
    """Every number of the mission. Heights in metres above the home ground (search, map) or
    above the site (descent profile); speeds m/s; gains 1/s; times s."""

    # altitudes
    takeoff_alt_m: float = 5.0
    search_alt_m: float = 30.0
    map_alt_m: float = 10.0
    map_min_alt_m: float = 8.0  # MAP descends slowly down to here
    alt_tolerance_m: float = 1.0
    abort_climb_m: float = 5.0  # an abort climbs at least this much (up to search_alt_m)
    # global command limits (the adapter clips again with its own)
    max_xy_speed_m_s: float = 3.0
    max_up_speed_m_s: float = 2.0
    max_down_speed_m_s: float = 1.5
    alt_hold_gain_per_s: float = 0.8
    # search
    search_pattern: str = "expanding_square"
    search_leg_m: float = 20.0  # expanding-square spacing / lawnmower row spacing
    search_extent_m: float = 120.0  # half-size of the searched square around the origin
    waypoint_tolerance_m: float = 2.0
    # the pattern is flown by velocity, v_xy = gain * (waypoint - position) clipped to
    # max_xy_speed_m_s: a position setpoint let the autopilot fly its own (higher) speed, the
    # camera footprints stopped overlapping and the site map had gaps (split-host rig)
    search_xy_gain_per_s: float = 0.8
    max_search_rounds: int = 3
    candidate_min_area_m2: float = 4.0
    candidate_min_area_px: int = 400  # used when a candidate has no ground area
    candidate_distance_scale_m: float = 20.0  # utility = area / (1 + distance / scale)
    candidates_max_age_s: float = 1.0
    excluded_area_radius_m: float = 10.0  # an area that failed is not chosen again
    camera_hfov_deg: float = 80.0  # for candidates without a ground offset
    camera_R_bodyxy_camxy: tuple[tuple[float, float], tuple[float, float]] = ((0.0, -1.0), (-1.0, 0.0))
    # approach (visual servoing)
    approach_gain_per_s: float = 0.6  # v_xy = gain * offset_m (map axes)
    approach_max_xy_speed_m_s: float = 2.0
    # the approach speeds up at most this fast (0: at once). The camera is fixed to the body, and
    # a multirotor tilts by atan(a / g) to accelerate: a step to 2 m/s moved the view 45 px (~7
    # deg at ~6 px/deg) and pushed an area chosen near the top edge out of it in 0.35 s (random
    # 112); at 0.5 m/s^2 the steady tilt is 2.9 deg (computed, not measured in flight). Slowing down is not limited (it is the servo's
    # own gain). A gimballed camera does not need it
    approach_max_accel_m_s2: float = 0.5
    approach_descent_speed_m_s: float = 1.0
    approach_descent_gate_m: float = 3.0  # descend only while |offset| is below this
    approach_center_tolerance_m: float = 0.7
    track_max_age_s: float = 0.5
    # map
    map_min_time_s: float = 5.0
    map_min_points: int = 2000
    map_descent_speed_m_s: float = 0.2
    map_hold_gain_per_s: float = 0.8
    # select
    require_approval: bool = False
    min_site_score: float = 0.0
    # sites scoring at least this fraction of the best are equals, and the nearest of them is
    # chosen: on a flat pad many sites reach the score's floor-limited maximum, and the list's
    # first could be 20 m off, a FINAL of climb, transit and a 30 m descent (~45 s of autopilot
    # drift) where one below the vehicle needs 15 s. 1.0: the best score, nearest among exact ties.
    # 0.3 was tried in session 23 (the score swings 2-3x between lists, so 0.9 picks among a
    # pad's sites by noise, 4-9 m off): crossings halved but the touchdown did not measurably
    # improve (-0.010 +- 0.007 m over 30 seeds), and the replay test found a site so chosen 17 mm
    # rough in the replayed map; see BENCHMARKS.md, session 23.
    select_equal_score_fraction: float = 0.9
    site_exclusion_radius_m: float = 2.0
    sites_max_age_s: float = 3.0
    # final
    final_xy_gain_per_s: float = 0.8
    final_max_xy_speed_m_s: float = 1.5
    final_xy_tolerance_m: float = 0.5  # descend only while this close over the site ...
    land_xy_tolerance_m: float = 0.08  # ... narrowing to this at the handover height (and to hand over)
    # What FINAL flies on. "held_offset": the autopilot's estimate moved by the LIO-minus-autopilot
    # offset taken when FINAL starts (the site was mapped and chosen in that frame), held through
    # the descent; "lio": that offset re-taken at every sweep. Closed loop: the LIO frame moved up
    # to 1.4 m against the truth in FINAL (flat ground, degenerate) while the autopilot drifted
    # ~0.1 m, so "held_offset" lands where the site was mapped; "lio" suits a LIO that holds.
    final_position: str = "held_offset"
    final_frame_shift_warn_m: float = 0.5  # notice when the two frames move apart this much in FINAL
    # a site farther than this when FINAL starts is reached at the transit altitude: climb in
    # place, fly over, descend (a level flight at mapping height flew into a tree crown, eval)
    final_transit_min_dist_m: float = 3.0
    final_transit_alt_m: float = 0.0  # above home; 0: search_alt_m (the height flown clear of all)
    # ... unless mapping's corridor to the site is mapped and all of it lies at least this far
    # below the vehicle: then the transit is flown level at the height FINAL starts at (0: always
    # climb). Only "below the vehicle" counts: the down-looking LiDAR sees nothing above its own
    # height, so a top near it may be the edge of the view, not of the thing (a tree crown)
    final_transit_level_clearance_m: float = 3.0
    final_transit_from_tolerance_m: float = 2.0  # the corridor starts this close to the vehicle or is not used
    descent_fast_m_s: float = 1.2
    descent_slow_m_s: float = 0.3
    descent_fast_height_m: float = 8.0  # full speed above, slow below descent_slow_height_m
    descent_slow_height_m: float = 2.5
    land_handover_height_m: float = 0.8  # below: committed to touch down (no abort), as `touchdown` says
    # How the last land_handover_height_m are flown. "offboard": offboard position setpoints on
    # the site (the autopilot's own position loop holds it; velocity setpoints on the mission's
    # 10 Hz loop let a 1 m/s gust push the vehicle 0.25 m in those 2 s, closed loop), the height
    # target touchdown_lead_s x touchdown_speed_m_s below the vehicle, until the autopilot reports
    # landed (its land detector); Land after touchdown_timeout_s. "autopilot": Land at the
    # handover height (PX4 land mode holds where it was handed over: in session 14's evaluation
    # 2-8 cm off the site, and it moved 6 cm more in the 2.5 s land)
    touchdown: str = "offboard"
    # PX4 lands at 0.7 m/s (MPC_LAND_SPEED); slower is longer in the gusts near the ground (the
    # evaluation's 1 m/s gusts moved the vehicle 0.1-0.3 m in the 2.7 s the last 0.8 m took at 0.3)
    touchdown_speed_m_s: float = 0.5
    touchdown_lead_s: float = 1.0
    touchdown_timeout_s: float = 10.0
    # Under offboard the horizontal setpoint leads the site by this gain x the vehicle's offset
    # from it (at most touchdown_xy_lead_max_m): the autopilot's position loop (PX4 MPC_XY_P 0.95)
    # then pulls back as if its gain were 0.95 x (1 + gain). 0: the site itself. In 24 seeded
    # offline touchdowns from 0.8 m in the evaluation's 1 m/s gusts (MultirotorSim, 10 Hz, 0.1 s
    # lag) the walk-free touchdown error went 0.111 -> 0.071 (1), 0.067 (1.5), 0.066 m (2)
    # (tools/bench/bench_touchdown.py). It assumes the autopilot's loop is slow against the
    # mission's 10 Hz: a vehicle that reached each setpoint within a tick would oscillate at a gain
    # over 1, so lower it for an autopilot tuned much stiffer than MPC_XY_P ~1
    touchdown_xy_gain: float = 1.5
    touchdown_xy_lead_max_m: float = 0.5
    # The ground lock (vision/ground_lock): once over the site in FINAL and below this height,
    # vision measures the camera's motion over the ground from the images, and FINAL flies on the
    # autopilot's estimate corrected by it (the estimate walks like GNSS; over a featureless pad
    # nothing else sees it). 0: off, the default: on 12 clean evaluation trials (session 15) it
    # took 0.02 m off the mean touchdown (0.091 vs 0.109 m), but on 9 more with the touchdown's
    # lead (session 16) it added 0.017 m (0.128 vs 0.111 m): its correction wandered 5-9 cm from
    # the walk in some landings (chains restarted, heights mismatched). The attitude it rectifies
    # with is on time (a clean recorded flight: 0.014 deg rms against the truth at the images'
    # stamps, no lag; session 15's 0.12 s was a starved host's). The correction is refused (and the
    # lock dropped) beyond ground_lock_max_correction_m; frames from below
    # ground_lock_min_height_m are not used.
    ground_lock_max_height_m: float = 0.0
    # ... and once FINAL descends (within its xy tolerance) no faster than this sideways: the
    # anchor and the chain's zero pair an image with the estimate at its capture time, and the
    # two clocks are a telemetry period apart (at 1 m/s that is 10 cm, closed loop)
    ground_lock_max_speed_m_s: float = 0.3
    ground_lock_min_height_m: float = 0.3
    ground_lock_max_correction_m: float = 0.3  # the site's margin: more is an error, not the walk
    ground_lock_height_tolerance: float = 0.3  # the lock's height vs the estimate's, as a fraction
    # a chain's first frames set its zero: their mean, not the anchor frame alone (whose attitude
    # error, 0.3 deg at 10 m, would offset the whole chain by 5 cm); the walk in this time is not seen
    ground_lock_settle_s: float = 1.0
    # the walk moves the correction millimetres per frame: a frame that moves it more than this
    # is a misregistration (closed loop: a 0.13 m step that stayed); after
    # ground_lock_jump_restart such frames in a row the chain is restarted (a bad keyframe)
    ground_lock_max_step_m: float = 0.05
    ground_lock_jump_restart: int = 5
    # The LiDAR lock (mapping/odometry lock_offset_m, services/mapping/lidarlock.py): in FINAL
    # mapping registers each sweep against the sweeps of the seconds before FINAL, so it sees the
    # autopilot's walk since the site was chosen wherever something upright stands round the
    # site. Flight takes each offset as what it moves FINAL's position by against flying on the
    # estimate with its held offset (LidarLockFollower: the LIO's own error of the moment
    # cancels), holds that between measurements, and carries it onto a new chain. An offset with
    # a standard deviation over lidar_lock_max_std_m is not taken; one over
    # lidar_lock_max_correction_m is refused for the rest of this FINAL. It comes before the
    # ground lock when both are on. On rendered FINAL descents flight's position was 3.3-5.1 cm
    # off the truth in the last second with it against 14 cm without (tools/bench/
    # bench_lidar_lock.py). On by default since session 21's 30-trial evaluation: 0.101 m from
    # the chosen site with it against 0.121 m without (paired: each touchdown moved back by its
    # last correction; nearer in 18 of the 26 landings that used it, 30 of 30 on safe ground),
    # once the LIO no longer kept the tilt the takeoff gave it (mapping lio.restart_after_takeoff:
    # a tilted LIO puts ground seen from 10 m centimetres off, and the lock, seeing the site from
    # 1 m, moved the vehicle by the difference). In session 20, without that, 0.126 vs 0.128 m.
    # CI flies it (tests/tools/test_closed_loop.py).
    lidar_lock: bool = True
    lidar_lock_max_std_m: float = 0.05
    lidar_lock_max_correction_m: float = 0.3  # the site's margin: more is an error, not the walk
    # the correction is smoothed over this long (s; 0: not): the offset against the autopilot's
    # estimate carries its white noise (the simulator's GNSS 2 cm at 10 Hz)
    lidar_lock_smooth_s: float = 0.5
    lidar_lock_settle_sweeps: int = 8  # each chain taken from the mean of its first this many
    # ... in a row whose offsets (mapping's, without the autopilot's white noise) lie within this
    # of each other (m, per axis; the later ones while they do not): a new chain's first offsets
    # can be a transient, and its zero, held to the ground, then
    # carries it (evaluation, no_safe_site 113: chain 1's first 8 offsets went -0.20 -> -0.10 m and
    # on to 0.00 within the next 4; the zero from them put the touchdown 0.31 m off, 0.12 without
    # the lock)
    lidar_lock_settle_spread_m: float = 0.04
    site_match_radius_m: float = 1.0
    # no abort on a falling score: the score (eq. 5) is a product of three floored reciprocals
    # and on safe ground moves 2-3x as the map refines (closed loop: 3.8e5 -> 1.8e5 on a pad);
    # validity is mapping's hard tests, re-run on the site in every search
    site_miss_limit: int = 2  # consecutive landing_sites without the site -> abort
    site_clear_radius_m: float = 2.0  # hazards closer than this (+ their radius) -> abort
    # a site with a hazard seen this close (+ its radius) within this many seconds is not chosen:
    # a person walking through is still about after the abort (the nearest-first re-selection
    # otherwise walked onto their path twice in the evaluation)
    hazard_memory_s: float = 30.0
    # ... and where it is heading: the sightings within this many seconds of the newest (mapping
    # keeps watching an abandoned site a while, services/mapping hazards.linger_s), fitted by a
    # straight walk at constant speed, exclude sites near the path ahead of it for the rest of
    # hazard_memory_s (a walker's next site was on their path: session 12). 0: sightings only.
    hazard_track_window_s: float = 5.0
    hazard_track_max_rms_m: float = 0.5  # worse fits (several movers, a turn) count as sightings only
    odometry_max_age_s: float = 1.0  # FINAL flies on telemetry corrected by the last odometry
    odometry_lost_timeout_s: float = 3.0
    # health and failsafes
    telemetry_max_age_s: float = 1.0
    require_vision: bool = True
    require_mapping: bool = True
    min_battery_takeoff: float = 0.5
    battery_low: float = 0.25
    battery_critical: float = 0.12
    vision_lost_timeout_s: float = 10.0
    mapping_lost_timeout_s: float = 10.0
    mapping_lost_action: str = "land"
    # the ground stations' liveliness (flight counts their gcs/alive tokens). "continue": the
    # mission needs none. "return": take off only with a ground station, and once every
    # station has been gone gcs_lost_timeout_s, return home (FINAL lands first: the site is
    # chosen and the descent under way; an operator's commands cannot reach the vehicle anyway)
    gcs_lost_action: str = "continue"
    gcs_lost_timeout_s: float = 10.0
    track_lost_timeout_s: float = 8.0
    # phase timeouts
    preflight_timeout_s: float = 60.0
    takeoff_timeout_s: float = 40.0
    search_timeout_s: float = 300.0
    approach_timeout_s: float = 90.0  # from the area's choice, across track-LOST holds
    # the tracked ground point may not wander further than this from where the candidate was
    # when chosen: beyond, the track slid along something (a long road) and is no longer the
    # area chosen (an evaluation flight followed a road 100 m to the world's edge)
    approach_max_drift_m: float = 20.0
    # a track re-detected (after LOST) this far from where the area was is another region of the
    # same class: the track is requested again on the fresh candidate nearest the area instead
    # (evaluation rough_paved 110: three areas given up within 4 s, each "drifted 22-31 m" 0.1 s
    # after a re-detection, then RETURN); the re-requests count towards the APPROACH timeout
    approach_redetect_max_jump_m: float = 8.0
    # a candidate whose box spans this share of the frame both ways (landable ground all round)
    # is not tracked: a box of the whole image follows the image itself, and a patch of uniform
    # terrain slides (evaluation random 118: every approach "drifted 20 m" within 6-12 s). The
    # vehicle flies to the candidate's ground point (fixed, from the autopilot's position) instead.
    approach_wide_fraction: float = 0.9
    # the same for a candidate whose box spans this share of the frame one way: a strip crossing
    # the view (a road, a yard's edge) has nothing along its length for a tracker to hold, and
    # the track slid along it (evaluation random 106; default 102's edge-cut strip lost its
    # score 4-8 times in an approach). > 1 turns it off
    approach_strip_fraction: float = 0.9
    # a candidate whose box comes within this many pixels of the image border is cut by it: a
    # track started on the part in view slides as the rest comes in (evaluation random 106;
    # random 103's top-edge box drifted 22 m in 1 s). SEARCH flies towards it at search altitude,
    # at most `candidate_look_max_m`, to see it whole before choosing; still cut at its ground
    # point or that far on, it is approached by its ground point without a track. False: a cut
    # candidate is chosen at once and tracked as any other
    approach_edge_cut: bool = True
    # the margin, a fraction of the image width (on both axes): 0.04 is 17 px of a 424 x 240
    # image over 69 x 42 deg, ~6 px per degree of tilt, and the approach's speed ramp tilts the
    # view by up to ~3 deg; a box closer to the border is pushed out of the view as the approach
    # starts (random 112: a box 5 px from the top edge went out within 0.35 s, before the ramp,
    # and the tracker lost it)
    candidate_edge_margin_frac: float = 0.04
    candidate_look_max_m: float = 15.0
    map_timeout_s: float = 60.0
    select_timeout_s: float = 30.0
    approval_timeout_s: float = 60.0
    final_timeout_s: float = 120.0
    hold_timeout_s: float = 120.0
    # the hold after the autopilot link came back ends on its own once the link has stayed up
    # this long, and the held phase goes on (0: the operator resumes, or hold_timeout_s returns).
    # A 3 s telemetry gap on a starved host ended an evaluation trial in a return (session 14)
    link_resume_after_s: float = 10.0
    aborted_timeout_s: float = 30.0
    return_timeout_s: float = 300.0
    landed_timeout_s: float = 10.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or f.name in ("search_pattern", "mapping_lost_action", "camera_R_bodyxy_camxy",
                                                 "final_position", "gcs_lost_action", "touchdown"):
                continue
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise MissionConfigError(f"mission.{f.name}: {v!r} is not a finite number")
            if v < 0:
                raise MissionConfigError(f"mission.{f.name}: {v!r} must not be negative")
        if self.final_position not in FINAL_POSITIONS:
            raise MissionConfigError(f"mission.final_position: {self.final_position!r} not in {FINAL_POSITIONS}")
        if self.touchdown not in TOUCHDOWNS:
            raise MissionConfigError(f"mission.touchdown: {self.touchdown!r} not in {TOUCHDOWNS}")
        if not (0 < self.touchdown_speed_m_s <= self.max_down_speed_m_s and self.touchdown_lead_s > 0):
            raise MissionConfigError("mission.touchdown_speed_m_s/touchdown_lead_s: need 0 < speed <= "
                                     "max_down_speed_m_s and a positive lead")
        if self.search_pattern not in SEARCH_PATTERNS:
            raise MissionConfigError(f"mission.search_pattern: {self.search_pattern!r} not in {SEARCH_PATTERNS}")
        if self.mapping_lost_action not in MAPPING_LOST_ACTIONS:
            raise MissionConfigError(
                f"mission.mapping_lost_action: {self.mapping_lost_action!r} not in {MAPPING_LOST_ACTIONS}"
            )
        if self.gcs_lost_action not in GCS_LOST_ACTIONS:
            raise MissionConfigError(f"mission.gcs_lost_action: {self.gcs_lost_action!r} not in {GCS_LOST_ACTIONS}")
        R = np.asarray(self.camera_R_bodyxy_camxy, dtype=float)
        if R.shape != (2, 2) or not np.all(np.isfinite(R)):
            raise MissionConfigError("mission.camera_R_bodyxy_camxy: must be a finite 2x2 matrix")
        for name in ("search_leg_m", "waypoint_tolerance_m", "candidate_distance_scale_m", "alt_tolerance_m",
                     "search_xy_gain_per_s"):
            if getattr(self, name) <= 0:
                raise MissionConfigError(f"mission.{name}: must be > 0")
        if not self.map_alt_m < self.search_alt_m:
            raise MissionConfigError("mission.map_alt_m: must be below search_alt_m")
        if not self.link_resume_after_s >= 0:
            raise MissionConfigError("mission.link_resume_after_s: must be >= 0")
        if not (self.hazard_track_window_s >= 0 and self.hazard_track_max_rms_m > 0):
            raise MissionConfigError("mission.hazard_track_window_s: must be >= 0, hazard_track_max_rms_m > 0")
        if self.map_min_alt_m > self.map_alt_m:
            raise MissionConfigError("mission.map_min_alt_m: must not be above map_alt_m")
        if not self.descent_slow_height_m < self.descent_fast_height_m:
            raise MissionConfigError("mission.descent_slow_height_m: must be below descent_fast_height_m")
        if not (self.lidar_lock_settle_spread_m > 0 and self.lidar_lock_settle_sweeps >= 0):
            raise MissionConfigError("mission.lidar_lock_settle_spread_m: must be > 0 (and settle_sweeps >= 0)")
        if not 0 < self.select_equal_score_fraction <= 1:
            raise MissionConfigError("mission.select_equal_score_fraction: must be in (0, 1]")
        if not 0 < self.descent_slow_m_s <= self.descent_fast_m_s <= self.max_down_speed_m_s:
            raise MissionConfigError(
                "mission.descent_slow_m_s/descent_fast_m_s: need 0 < slow <= fast <= max_down_speed_m_s"
            )
        if not self.candidate_edge_margin_frac < 0.5:
            raise MissionConfigError("mission.candidate_edge_margin_frac: must be below 0.5 (of the image width)")
        if not self.battery_critical <= self.battery_low <= 1.0:
            raise MissionConfigError("mission.battery_critical/battery_low: need critical <= low <= 1")
        if not 0 < self.land_xy_tolerance_m <= self.final_xy_tolerance_m:
            raise MissionConfigError("mission.land_xy_tolerance_m: need 0 < land_xy_tolerance_m <= final_xy_tolerance_m")
        if self.site_miss_limit < 1 or self.max_search_rounds < 1:
            raise MissionConfigError("mission.site_miss_limit/max_search_rounds: must be >= 1")

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> MissionConfig:
        """Build from plain values; unknown keys are refused with the key named."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise MissionConfigError(f"mission.{unknown[0]}: unknown key (known: {', '.join(sorted(names))})")
        vals = dict(values)
        if "camera_R_bodyxy_camxy" in vals:
            vals["camera_R_bodyxy_camxy"] = tuple(tuple(float(x) for x in row) for row in vals["camera_R_bodyxy_camxy"])
        return cls(**vals)

    def phase_timeout_s(self, phase: str) -> float | None:
        """The timeout of ``phase`` (None: no timeout, terminal phases)."""
        return {
            PREFLIGHT: self.preflight_timeout_s,
            TAKEOFF: self.takeoff_timeout_s,
            SEARCH: self.search_timeout_s,
            APPROACH: self.approach_timeout_s,
            MAP: self.map_timeout_s,
            SELECT: self.select_timeout_s,
            FINAL: self.final_timeout_s,
            HOLD: self.hold_timeout_s,
            ABORTED: self.aborted_timeout_s,
            RETURN: self.return_timeout_s,
            LANDED: self.landed_timeout_s,
        }.get(phase)


# --------------------------------------------------------------------------------------------
# Events (inputs). Arrays: float64, map frame (ENU, z up), metres.
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Tick:
    """Time passes; the mission runs its phase step (setpoints, timeouts) on ticks."""

    now_s: float


@dataclass(frozen=True)
class Telemetry:
    """The autopilot's estimate. position_map/velocity_map: (3,), m and m/s, map.
    yaw_rad: map yaw (from east, CCW). battery: 0..1 or None."""

    now_s: float
    position_map: np.ndarray
    velocity_map: np.ndarray
    yaw_rad: float
    armed: bool
    in_air: bool
    landed: bool
    battery: float | None = None
    captured_s: float | None = None  # mission-clock time the position is of (None: now_s)


@dataclass(frozen=True)
class Odometry:
    """LiDAR-inertial odometry: position_map (3,), m, map (the landing sites' frame)."""

    now_s: float
    position_map: np.ndarray
    yaw_rad: float
    degenerate: bool = False
    captured_s: float | None = None  # when the sweep was taken (mission clock); None: now_s
    lock_offset: np.ndarray | None = None  # (2,) m: the LiDAR lock's walk correction (FINAL)
    lock_std_m: float | None = None
    lock_chain: int = 0  # the lock's reference: 0 the site's, later ones start from zero


@dataclass(frozen=True)
class CandidateInfo:
    """One landing-area candidate of a camera frame. centroid_px: (2,) px (x right, y down);
    offset_m: (2,) m ground offset from the optical axis in camera x/y, if vision knows it."""

    id: int
    class_id: int
    area_px: int
    area_m2: float | None
    centroid_px: np.ndarray
    bbox_xywh: np.ndarray | None = None
    offset_m: np.ndarray | None = None


@dataclass(frozen=True)
class Candidates:
    """Candidates of one frame; width/height: image size, px; altitude_m: height the frame was
    taken at (None: the mission uses its own)."""

    now_s: float
    seq: int
    width: int
    height: int
    candidates: Sequence[CandidateInfo]
    altitude_m: float | None = None


@dataclass(frozen=True)
class Track:
    """Tracker output. state in TRACK_STATES; offset_m: (2,) m target minus image centre on the
    ground, camera x/y axes; offset_px: (2,) px; request_id: the request it answers (None: any)."""

    now_s: float
    state: str
    offset_m: np.ndarray | None
    offset_px: np.ndarray | None = None
    reacquired: bool = False
    score: float = 0.0
    request_id: int | None = None
    # tilt-free ground offset, map x/y (vision's ground_offset_map_m), and when the frame was
    # taken (mission clock): the target is then a fixed ground point, whatever the latency
    offset_map: np.ndarray | None = None
    captured_s: float | None = None


@dataclass(frozen=True)
class Site:
    """A landing site: position (3,), m, map (ground point); yaw_rad: chosen landing yaw."""

    position: np.ndarray
    score: float
    yaw_rad: float = math.nan
    class_id: int | None = None
    # mapping's corridor to the site: its highest mapped point (map z; None: not mapped enough to
    # say) from where the vehicle was (`transit_from`, map) when the site was searched
    transit_top: float | None = None
    transit_from: np.ndarray | None = None


@dataclass(frozen=True)
class LandingSites:
    now_s: float
    sites: Sequence[Site]
    rejected: dict[str, int] = field(default_factory=dict)
    no_site_reason: str | None = None
    n_map_points: int = 0
    # mapping's re-test of the site being landed on (the flight/state target it was given):
    target_query: np.ndarray | None = None  # (3,) map, the target mapping tested
    target: Site | None = None  # the passing candidate nearest to it; None: it failed
    target_reason: str | None = None  # the failed test when target is None


@dataclass(frozen=True)
class Hazard:
    """Something that must not be landed on: kind in HAZARD_KINDS, position (3,), m, map
    (odometry frame), radius_m its extent."""

    now_s: float
    kind: str
    position: np.ndarray
    radius_m: float = 0.5


@dataclass(frozen=True)
class ServiceAlive:
    """Liveliness of another service (``vision``, ``mapping``), or ``gcs``: any ground station."""

    now_s: float
    name: str
    alive: bool


@dataclass(frozen=True)
class OperatorCommand:
    now_s: float
    cmd: str


@dataclass(frozen=True)
class LinkLost:
    now_s: float
    reason: str = ""


@dataclass(frozen=True)
class LinkRestored:
    now_s: float


@dataclass(frozen=True)
class GroundLock:
    """vision/ground_lock: state "LOCKED" or "LOST"; offset_h (2,): (camera - the anchor frame's
    nadir point) in map x/y over the camera's height; scale: anchor height over height now;
    captured_s / anchor_captured_s: mission-clock capture times of the frame and the anchor."""

    now_s: float
    request_id: int
    state: str
    anchor_seq: int
    offset_h: np.ndarray | None
    scale: float | None
    captured_s: float | None = None
    anchor_captured_s: float | None = None


Event = Union[
    Tick, Telemetry, Odometry, Candidates, Track, LandingSites, Hazard, ServiceAlive, OperatorCommand,
    LinkLost, LinkRestored, GroundLock,
]


# --------------------------------------------------------------------------------------------
# Commands (outputs)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Arm:
    pass


@dataclass(frozen=True)
class Takeoff:
    """Take off to alt_m above home."""

    alt_m: float


@dataclass(frozen=True)
class VelocitySetpoint:
    """v_map: (3,), m/s, map. yaw_rad: map yaw to hold (None: keep); yaw_rate_rad_s: CCW."""

    v_map: np.ndarray
    yaw_rad: float | None = None
    yaw_rate_rad_s: float | None = None


@dataclass(frozen=True)
class PositionSetpoint:
    """p_map: (3,), m, map (autopilot's estimate frame); yaw_rad: map yaw (None: keep)."""

    p_map: np.ndarray
    yaw_rad: float | None = None


@dataclass(frozen=True)
class Hold:
    pass


@dataclass(frozen=True)
class Land:
    pass


@dataclass(frozen=True)
class ReturnToLaunch:
    pass


@dataclass(frozen=True)
class Disarm:
    pass


@dataclass(frozen=True)
class RequestTrack:
    request_id: int
    candidate_id: int | None
    candidates_seq: int | None
    bbox_xywh: np.ndarray | None = None


@dataclass(frozen=True)
class StopTrack:
    request_id: int


@dataclass(frozen=True)
class StartGroundLock:
    request_id: int


@dataclass(frozen=True)
class StopGroundLock:
    request_id: int


@dataclass(frozen=True)
class PhaseChanged:
    old: str
    new: str
    reason: str
    now_s: float


@dataclass(frozen=True)
class Notice:
    """Something the operator should see (logged and published by the service)."""

    level: str  # "info" | "warning" | "error"
    text: str


Command = Union[
    Arm, Takeoff, VelocitySetpoint, PositionSetpoint, Hold, Land, ReturnToLaunch, Disarm, RequestTrack,
    StopTrack, StartGroundLock, StopGroundLock, PhaseChanged, Notice,
]
VEHICLE_COMMANDS = (Arm, Takeoff, VelocitySetpoint, PositionSetpoint, Hold, Land, ReturnToLaunch, Disarm)


@dataclass(frozen=True)
class MissionState:
    """Snapshot for ``flight/state``."""

    phase: str
    previous_phase: str | None
    reason: str
    phase_time_s: float
    mission_time_s: float
    target_map: np.ndarray | None
    awaiting_approval: bool
    search_round: int
    link_ok: bool
    hold_kind: str | None
    rejected_inputs: dict[str, int]
    target_class_id: int | None = None
    lock_correction_m: np.ndarray | None = None  # FINAL: the ground lock's correction (map x/y)


# --------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------


def final_xy_tolerance_m(height_m: float, cfg: MissionConfig) -> float:
    """How far off the site (m, horizontal) FINAL may be and still descend at ``height_m``:
    final_xy_tolerance_m from descent_slow_height_m up, narrowing linearly to
    land_xy_tolerance_m at land_handover_height_m and below."""
    lo, hi = cfg.land_handover_height_m, cfg.descent_slow_height_m
    if height_m >= hi:
        return cfg.final_xy_tolerance_m
    if height_m <= lo or hi <= lo:
        return cfg.land_xy_tolerance_m
    a = (height_m - lo) / (hi - lo)
    return cfg.land_xy_tolerance_m + a * (cfg.final_xy_tolerance_m - cfg.land_xy_tolerance_m)


def touchdown_setpoint(site_xy: np.ndarray, vehicle: np.ndarray, cfg: MissionConfig) -> np.ndarray:
    """The touchdown's position setpoint (3,) in the autopilot's frame: over the site ``site_xy``
    (2,), led by touchdown_xy_gain x the vehicle's offset from it (capped), its height
    touchdown_lead_s x touchdown_speed_m_s below the vehicle ``vehicle`` (3,)."""
    site_xy = np.asarray(site_xy, float)
    xy = site_xy + clip_norm(cfg.touchdown_xy_gain * (site_xy - vehicle[:2]), cfg.touchdown_xy_lead_max_m)
    return np.array([xy[0], xy[1], float(vehicle[2]) - cfg.touchdown_speed_m_s * cfg.touchdown_lead_s])


def descent_speed_m_s(height_m: float, cfg: MissionConfig) -> float:
    """Descent speed (m/s, positive down) at ``height_m`` above the site: fast high up, slow
    near the ground, linear in between."""
    h = float(height_m)
    if h >= cfg.descent_fast_height_m:
        return cfg.descent_fast_m_s
    if h <= cfg.descent_slow_height_m:
        return cfg.descent_slow_m_s
    f = (h - cfg.descent_slow_height_m) / (cfg.descent_fast_height_m - cfg.descent_slow_height_m)
    return cfg.descent_slow_m_s + f * (cfg.descent_fast_m_s - cfg.descent_slow_m_s)


def search_waypoints(pattern: str, leg_m: float, extent_m: float) -> list[np.ndarray]:
    """Waypoints (2,), m, relative to the search origin: an expanding square (legs E, N, W, S
    growing by ``leg_m`` every second leg) or a lawnmower (rows along x, ``leg_m`` apart), both
    within +-``extent_m``. The first waypoint is the origin itself."""
    out = [np.zeros(2)]
    if pattern == "expanding_square":
        dirs = (np.array([1.0, 0.0]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]), np.array([0.0, -1.0]))
        p = np.zeros(2)
        i = 0
        while True:
            p = p + dirs[i % 4] * leg_m * (i // 2 + 1)
            if np.max(np.abs(p)) > extent_m:
                break
            out.append(p.copy())
            i += 1
    elif pattern == "lawnmower":
        n_rows = int(math.floor(2 * extent_m / leg_m)) + 1
        for r in range(n_rows):
            y = -extent_m + r * leg_m
            xs = (-extent_m, extent_m) if r % 2 == 0 else (extent_m, -extent_m)
            out.extend([np.array([xs[0], y]), np.array([xs[1], y])])
    else:
        raise MissionConfigError(f"mission.search_pattern: {pattern!r} not in {SEARCH_PATTERNS}")
    return out


def _finite(*arrays) -> bool:
    for a in arrays:
        if a is None:
            return False
        if not np.all(np.isfinite(np.asarray(a, dtype=float))):
            return False
    return True


def _vec(a, n: int, name: str) -> np.ndarray:
    v = np.asarray(a, dtype=float).reshape(-1)
    if v.shape != (n,):
        raise MissionInputError(f"{name}: shape {v.shape}, expected ({n},)")
    if not np.all(np.isfinite(v)):
        raise MissionInputError(f"{name}: non-finite values {v}")
    return v


# --------------------------------------------------------------------------------------------
# The mission
# --------------------------------------------------------------------------------------------


class LidarLockFollower:
    """Flight's side of the LiDAR lock: from mapping's offsets, as what each moves FINAL's
    position by against flying on the autopilot's estimate (``raw``, see Mission._on_lidar_lock),
    the correction flown (``corr``, None before one), held between measurements.

    Each chain of offsets (the first reference, then each one mapping anchors out of its reach)
    is taken only after ``settle_sweeps`` of it in a row within ``settle_spread_m`` of each other,
    from their mean: one sweep's offset carries a sample of the estimate's white noise (a
    closed-loop FINAL held one such for its whole crossing), and a new chain's first ones can be
    a transient. A later chain measures from a zero of its own, that mean, onto which the
    correction held is carried (the walk in between is not seen). What is taken is smoothed
    over ``smooth_s`` against the same noise. Pure; tools/bench/bench_lidar_lock.py flies it too."""

    def __init__(self, settle_sweeps: int, smooth_s: float, settle_spread_m: float = math.inf) -> None:
        self.settle_sweeps, self.smooth_s = int(settle_sweeps), float(smooth_s)
        self.settle_spread_m = float(settle_spread_m)
        self.reset()

    def reset(self) -> None:
        self.corr: np.ndarray | None = None
        self._t = 0.0
        self._chain: int | None = None
        self._carry = self._zero = np.zeros(2)
        # a settling chain's last offsets: (what flight takes, mapping's own), at least one
        self._window: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=max(self.settle_sweeps, 1))
        self._settled = False
        self._fresh = False  # the next accepted is a chain's first: not smoothed from the value carried

    def propose(self, raw: np.ndarray, chain: int, lock_offset: np.ndarray | None = None) -> np.ndarray | None:
        """The correction this offset asks for; None while its chain settles. ``lock_offset``:
        mapping's offset itself, which the spread is judged on when given (``raw`` has the
        autopilot's white noise in it, 2 cm a sample in the simulator, and 8 such spread ~6 cm)."""
        raw = np.asarray(raw, float)[:2]
        seen = raw if lock_offset is None else np.asarray(lock_offset, float)[:2]
        if chain != self._chain:
            self._chain, self._settled = chain, False
            self._window.clear()
            self._carry = self.corr.copy() if self.corr is not None else np.zeros(2)
        if not self._settled:
            self._window.append((raw.copy(), seen.copy()))
            if len(self._window) < self._window.maxlen:
                return None
            w = np.asarray(self._window)  # (n, 2, 2)
            if float(np.max(np.ptp(w[:, 1], axis=0))) > self.settle_spread_m:
                return None
            mean = w[:, 0].mean(axis=0)
            self._zero = np.zeros(2) if chain == 0 else mean
            self._settled = self._fresh = True
            raw = mean  # the chain's first value: its mean, not the last sweep's
        return self._carry + raw - self._zero

    def accept(self, corr: np.ndarray, now_s: float) -> None:
        if self.corr is not None and self.smooth_s > 0 and not self._fresh:
            a = 1.0 - math.exp(-max(0.0, now_s - self._t) / self.smooth_s)
            corr = self.corr + a * (np.asarray(corr, float) - self.corr)
        self.corr, self._t, self._fresh = np.asarray(corr, float).copy(), now_s, False


class Mission:
    """The landing mission. ``handle(event) -> list[Command]``; see the module docstring."""

    def __init__(self, config: MissionConfig | None = None) -> None:
        self.cfg = config or MissionConfig()
        self._R_cam = np.asarray(self.cfg.camera_R_bodyxy_camxy, dtype=float)
        self.phase = PREFLIGHT
        self.previous_phase: str | None = None
        self.reason = "start"
        self._now: float | None = None
        self._t_start: float | None = None
        self._phase_since = 0.0
        self._out: list = []
        self.rejected_inputs: dict[str, int] = {}
        # knowledge
        self._tel: Telemetry | None = None
        self._pos_hist: deque[tuple[float, np.ndarray]] = deque(maxlen=100)  # (now_s, position_map)
        self._home_z: float | None = None
        self._odom: Odometry | None = None
        self._cands: Candidates | None = None
        self._track: Track | None = None
        self._sites: LandingSites | None = None
        self._best_known: Site | None = None
        self._alive: dict[str, bool] = {}
        self._gcs_gone_since: float | None = None  # every ground station gone since (mission clock)
        self.link_ok = True
        self._link_up_since = 0.0  # when the autopilot link last came back
        self._battery_action_done = False
        self._battery_low = False  # the low-battery landing is on: no new search, home if no site
        # phase context
        self._hold_kind: str | None = None
        self._resume: str | None = None
        self._after_abort: str = SELECT
        self._abort_target_h = 0.0
        self._search_origin: np.ndarray | None = None
        self._waypoints: list[np.ndarray] = []
        self._wp_index = 0
        self._search_round = 1
        self._search_yaw: float | None = None
        self._excluded_areas: list[np.ndarray] = []
        self._excluded_sites: list[np.ndarray] = []
        self._hazards: list[tuple[float, np.ndarray, float]] = []  # (seen at, xy, radius)
        self._request_id = 0
        self._tracking = False
        self._target_ground_xy: np.ndarray | None = None
        self._approach_origin_xy: np.ndarray | None = None  # the first tracked ground point
        self._approach_fixed = False  # approaching a fixed ground point (an area filling the view)
        self._approach_since: float | None = None
        self._approach_yaw: float | None = None
        self._approach_v: tuple[np.ndarray, float] | None = None  # last (v_xy, time) the approach commanded
        self._rerequest_pending = False
        self._hold_xy: np.ndarray | None = None
        self._hold_z: float | None = None
        self._proposed: Site | None = None
        self._awaiting = False
        self._site: Site | None = None
        self._site_origin: np.ndarray | None = None  # where the FINAL site was when chosen
        self._search_climb_xy: np.ndarray | None = None  # SEARCH below its altitude: climb here first
        self._look_origin_xy: np.ndarray | None = None  # SEARCH flying to see a cut candidate whole: from here
        self._redetected = False  # the newest track re-detected the target: check where
        self._final_offset: np.ndarray | None = None  # LIO minus autopilot, held through FINAL
        self._final_near = self._final_transit_up = False  # FINAL transit: over the site / climbed
        self._transit_h = self.cfg.search_alt_m  # FINAL transit height above home, set on entry
        self._frame_shift_noticed = False
        self._site_misses = 0
        self._handover = False  # below the handover height: committed to touch down
        self._lock_id = 0  # ground lock: request id; active; its anchor; the correction it gives
        self._lock_active = False
        self._lock_anchor_seq: int | None = None
        self._lock_anchor_xy = np.zeros(2)
        self._lock_anchor_h = math.nan
        self._lock_corr = np.zeros(2)
        self._lock_carried = np.zeros(2)  # the correction when the chain began
        self._lock_settle: list[np.ndarray] = []  # a chain's first raw corrections
        self._lock_bias: np.ndarray | None = None  # their mean: the chain's zero
        self._lock_t0 = 0.0
        self._lock_jumps = 0
        self._lock_refused = False
        # the LiDAR lock's correction taken in this FINAL (see _on_lidar_lock)
        self._lidar = LidarLockFollower(self.cfg.lidar_lock_settle_sweeps, self.cfg.lidar_lock_smooth_s,
                                        self.cfg.lidar_lock_settle_spread_m)
        self._lidar_refused = False
        self.lidar_lock_counts: dict[str, int] = {}
        self.lock_counts: dict[str, int] = {}
        self._handover_since = 0.0
        self._landing_sent = False  # Land sent: the autopilot touches down
        self._final_blind = False
        self._odom_bad_since: float | None = None

    # ---- public -----------------------------------------------------------------------------

    @property
    def now_s(self) -> float:
        return self._now if self._now is not None else 0.0

    def state(self) -> MissionState:
        target, target_class = None, None
        if self.phase == FINAL and self._site is not None:
            target, target_class = self._site.position.copy(), self._site.class_id
        elif self.phase == SELECT and self._proposed is not None:
            target, target_class = self._proposed.position.copy(), self._proposed.class_id
        return MissionState(
            phase=self.phase,
            previous_phase=self.previous_phase,
            reason=self.reason,
            phase_time_s=self.now_s - self._phase_since,
            mission_time_s=0.0 if self._t_start is None else self.now_s - self._t_start,
            target_map=target,
            target_class_id=target_class,
            awaiting_approval=self._awaiting,
            search_round=self._search_round,
            link_ok=self.link_ok,
            hold_kind=self._hold_kind if self.phase == HOLD else None,
            rejected_inputs=dict(self.rejected_inputs),
            lock_correction_m=self._lidar.corr.copy() if self.phase == FINAL and self._lidar.corr is not None
            else self._lock_corr.copy() if self.phase == FINAL and self._lock_anchor_seq is not None else None,
        )

    def handle(self, event: Event) -> list[Command]:
        """Take one event, return the commands to execute in order. Bad events are refused
        (counted in ``rejected_inputs``, reported once per kind) and change nothing."""
        self._out = []
        now = getattr(event, "now_s", None)
        if not isinstance(now, (int, float)) or isinstance(now, bool) or not math.isfinite(now):
            self._reject("time", f"event {type(event).__name__} without a finite now_s")
            return self._flush()
        if self._now is None:
            self._now = self._t_start = self._phase_since = float(now)
        self._now = max(self._now, float(now))  # the clock never goes back
        handler = self._HANDLERS.get(type(event))
        if handler is None:
            self._reject("type", f"unknown event type {type(event).__name__}")
            return self._flush()
        try:
            handler(self, event)
        except MissionInputError as e:
            self._reject(type(event).__name__, str(e))
        return self._flush()

    # ---- plumbing ---------------------------------------------------------------------------

    def _flush(self) -> list[Command]:
        out, self._out = self._out, []
        if not self.link_ok:
            out = [c for c in out if not isinstance(c, VEHICLE_COMMANDS)]
        return out

    def _emit(self, *cmds) -> None:
        self._out.extend(cmds)

    def _notice(self, level: str, text: str) -> None:
        getattr(logger, {"info": "info", "warning": "warning", "error": "error"}[level])("mission: %s", text)
        self._emit(Notice(level, text))

    def _reject(self, kind: str, text: str) -> None:
        n = self.rejected_inputs.get(kind, 0) + 1
        self.rejected_inputs[kind] = n
        if n == 1:
            self._notice("warning", f"refused input ({kind}): {text}; further ones are counted")

    def _phase_time(self) -> float:
        return self.now_s - self._phase_since

    def _goto(self, new: str, reason: str, **ctx) -> None:
        """Change phase (PhaseChanged first, then the new phase's entry commands)."""
        blind_landing = new == FINAL and ctx.get("site", "keep") is None
        if new in ACTIVE and not ctx.get("skip_service_check") and not blind_landing:
            missing = self._missing_service()
            if missing is not None:
                resume = SEARCH if new == APPROACH else new  # no track request was sent yet
                self._enter_hold(f"{missing}_lost", resume=resume, reason=f"{reason}; but {missing} is gone")
                return
        old = self.phase
        if old == FINAL and new != FINAL:
            self._stop_ground_lock()
        self.previous_phase, self.phase, self.reason = old, new, reason
        self._phase_since = self.now_s
        logger.info("mission: %s -> %s (%s)", old, new, reason)
        self._emit(PhaseChanged(old, new, reason, self.now_s))
        self._awaiting = False
        enter = self._ENTER.get(new)
        if enter is not None:
            enter(self, **ctx)

    def _missing_service(self) -> str | None:
        if self.cfg.require_vision and not self._alive.get("vision", False):
            return "vision"
        if self.cfg.require_mapping and not self._alive.get("mapping", False):
            return "mapping"
        return None

    # ---- knowledge --------------------------------------------------------------------------

    def _height(self) -> float:
        """Height above home ground from telemetry (nan without telemetry)."""
        if self._tel is None:
            return math.nan
        return float(self._tel.position_map[2]) - (self._home_z or 0.0)

    def _pos(self) -> np.ndarray:
        return self._tel.position_map if self._tel is not None else np.full(3, np.nan)

    def _yaw(self) -> float:
        return self._tel.yaw_rad if self._tel is not None else 0.0

    def _airborne(self) -> bool:
        return self._tel is not None and self._tel.in_air and not self._tel.landed

    def _fresh(self, ev, max_age_s: float) -> bool:
        return ev is not None and self.now_s - ev.now_s <= max_age_s

    def _lio_offset(self) -> np.ndarray | None:
        """LIO minus autopilot position (3,) at the last sweep's capture time; None without both."""
        o = self._odom
        if o is None or self._tel is None or not self._pos_hist:
            return None
        return o.position_map - self._pos_at(o.captured_s if o.captured_s is not None else o.now_s)

    def _final_pos(self) -> np.ndarray:
        """Position (3,) in the map (LIO) frame now: the autopilot's estimate, which is frequent
        and fresh, moved by the LIO-minus-autopilot offset (see MissionConfig.final_position),
        and in FINAL by the ground lock's correction of its walk."""
        off = self._lio_offset()
        if off is None:
            p = self._odom.position_map
        elif self.cfg.final_position == "lio" or self._final_offset is None:
            p = self._pos() + off
        else:
            p = self._pos() + self._final_offset
        if self.phase == FINAL and self._lidar.corr is not None:
            p = p.copy()  # the autopilot's estimate in the site's frame, the lock's walk taken out
            p[:2] = p[:2] + self._lidar.corr
        elif self.phase == FINAL and self._lock_corr.any():
            p = p + np.array([self._lock_corr[0], self._lock_corr[1], 0.0])
        return p

    def _est_at(self, t_s: float) -> np.ndarray:
        """FINAL's position (3,) at mission time t_s without the ground lock's correction."""
        off = self._final_offset if self.cfg.final_position != "lio" else None
        if off is None:
            off = self._lio_offset()
        return self._pos_at(t_s) + (off if off is not None else 0.0)

    def _lock_count(self, what: str) -> None:
        self.lock_counts[what] = self.lock_counts.get(what, 0) + 1

    def _start_ground_lock(self) -> None:
        self._lock_id += 1
        self._lock_active, self._lock_anchor_seq = True, None
        self._emit(StartGroundLock(self._lock_id))

    def _stop_ground_lock(self) -> None:
        if self._lock_active:
            self._lock_active = False
            self._emit(StopGroundLock(self._lock_id))

    def _on_ground_lock(self, ev: GroundLock) -> None:
        c = self.cfg
        if self.phase != FINAL or not self._lock_active or ev.request_id != self._lock_id or self._site is None:
            return
        if ev.state != "LOCKED" or ev.offset_h is None or ev.scale is None:
            self._lock_count("lost")
            return
        off = _vec(ev.offset_h, 2, "ground_lock.offset_h")
        if not (math.isfinite(ev.scale) and ev.scale > 0):
            raise MissionInputError(f"ground_lock.scale: {ev.scale}")
        site_z = float(self._site.position[2])
        t = ev.captured_s if ev.captured_s is not None else ev.now_s
        if self._tel is not None and float(np.linalg.norm(self._tel.velocity_map[:2])) > 2 * c.ground_lock_max_speed_m_s:
            self._lock_count("moving")  # a gust: image and estimate times apart by more than the walk
            return
        if ev.anchor_seq != self._lock_anchor_seq:  # a new chain: where its anchor frame was taken
            t_a = ev.anchor_captured_s if ev.anchor_captured_s is not None else t
            if not self._pos_hist or t_a < self._pos_hist[0][0]:
                self._lock_count("anchor_too_old")
                self._stop_ground_lock()
                self._start_ground_lock()  # anchor anew on a frame the history still covers
                return
            pa = self._est_at(t_a)
            h_a = float(pa[2]) - site_z
            if not h_a > c.ground_lock_min_height_m:
                self._lock_count("anchor_too_low")
                return
            self._lock_anchor_seq = ev.anchor_seq
            self._lock_anchor_xy = pa[:2]
            self._lock_anchor_h = h_a
            self._lock_carried = self._lock_corr.copy()  # a new chain carries the correction so far
            self._lock_settle, self._lock_bias, self._lock_t0 = [], None, t_a
        h = self._lock_anchor_h / ev.scale  # the anchor's height through the images' scale
        if h < c.ground_lock_min_height_m:
            self._lock_count("too_low")
            return
        pe = self._est_at(t)
        h_est = float(pe[2]) - site_z
        if abs(h - h_est) > c.ground_lock_height_tolerance * max(h_est, 1.0):
            self._lock_count("height_mismatch")
            return
        raw = self._lock_anchor_xy + off * h - pe[:2]  # the estimate's walk since the anchor, as seen
        if self._lock_bias is None:
            self._lock_settle.append(raw)
            if t - self._lock_t0 < c.ground_lock_settle_s:
                self._lock_count("settling")
                return
            self._lock_bias = np.mean(self._lock_settle, axis=0)
        corr = self._lock_carried + raw - self._lock_bias
        if float(np.linalg.norm(corr - self._lock_corr)) > c.ground_lock_max_step_m:
            self._lock_count("jump")
            self._lock_jumps += 1
            if self._lock_jumps >= c.ground_lock_jump_restart:
                self._lock_count("restart")
                self._lock_jumps = 0
                self._stop_ground_lock()
                self._start_ground_lock()  # a new chain, carrying the correction held
            return
        self._lock_jumps = 0
        n = float(np.linalg.norm(corr))
        if n > c.ground_lock_max_correction_m:
            self._lock_count("correction_too_large")
            self._notice("warning", f"ground lock would move FINAL's position {n:.2f} m: dropped, "
                                    "flying on the estimate")
            self._lock_corr = np.zeros(2)
            self._stop_ground_lock()
            self._lock_refused = True  # for this FINAL
            return
        self._lock_count("used")
        self._lock_corr = corr

    def _check_final_offset(self) -> None:
        """FINAL, "held_offset": hold the LIO-minus-autopilot offset from the first one known
        (normally the selection's) and say so once when the two frames move apart."""
        off = self._lio_offset()
        if off is None or self.cfg.final_position == "lio":
            return
        if self._final_offset is None:
            self._final_offset = off
            return
        shift = float(np.linalg.norm(off[:2] - self._final_offset[:2]))
        if not self._frame_shift_noticed and shift > self.cfg.final_frame_shift_warn_m:
            self._frame_shift_noticed = True
            self._notice("warning", f"LIO and autopilot frames moved {shift:.2f} m apart in FINAL; "
                                    "flying on the offset held since the site was chosen")

    def _odom_ok(self) -> bool:
        return self._fresh(self._odom, self.cfg.odometry_max_age_s) and not self._odom.degenerate

    # ---- event handlers ---------------------------------------------------------------------

    def _on_tick(self, ev: Tick) -> None:
        if not self.link_ok or self.phase in TERMINAL:
            return
        if self._gcs_lost_return():
            return
        timeout = self.cfg.approval_timeout_s if (self.phase == SELECT and self._awaiting) else None
        if timeout is None:
            timeout = self._hold_timeout() if self.phase == HOLD else self.cfg.phase_timeout_s(self.phase)
        elapsed = self._phase_time()
        if self.phase == APPROACH and self._approach_since is not None:
            elapsed = self.now_s - self._approach_since  # the LOST/reacquired holds do not restart it
        if timeout is not None and elapsed > timeout:
            self._on_timeout()
            return
        step = self._STEP.get(self.phase)
        if step is not None:
            step(self)

    def _gcs_lost_return(self) -> bool:
        """gcs_lost_action "return": every ground station gone for gcs_lost_timeout_s -> RETURN."""
        c = self.cfg
        since = self._gcs_gone_since
        if c.gcs_lost_action != "return" or since is None or self.now_s - since < c.gcs_lost_timeout_s:
            return False
        if self.phase in (FINAL, RETURN, LANDED, PREFLIGHT) or not self._airborne():
            return False
        self._leave_tracking()
        self._goto(RETURN, f"ground station gone for {self.now_s - since:.0f} s")
        return True

    def _pos_at(self, t_s: float | None) -> np.ndarray:
        """The vehicle position (3,) at mission time t_s, from the telemetry history."""
        h = self._pos_hist
        if t_s is None or not h:
            return self._pos()
        if t_s <= h[0][0]:
            return h[0][1]
        if t_s >= h[-1][0]:
            return h[-1][1]
        i = bisect.bisect_right(h, t_s, key=lambda e: e[0])  # h[i-1].t <= t_s < h[i].t
        (t0, p0), (t1, p1) = h[i - 1], h[i]
        a = 0.0 if t1 <= t0 else (t_s - t0) / (t1 - t0)
        return p0 + a * (p1 - p0)

    def _on_telemetry(self, ev: Telemetry) -> None:
        pos = _vec(ev.position_map, 3, "telemetry.position_map")
        vel = _vec(ev.velocity_map, 3, "telemetry.velocity_map")
        if not math.isfinite(ev.yaw_rad):
            raise MissionInputError(f"telemetry.yaw_rad: {ev.yaw_rad}")
        batt = ev.battery
        if batt is not None and not math.isfinite(batt):
            batt = None
        ev = dataclasses.replace(ev, position_map=pos, velocity_map=vel, battery=batt)
        self._tel = ev
        t = ev.captured_s if ev.captured_s is not None and ev.captured_s <= ev.now_s else ev.now_s
        if self._pos_hist and t < self._pos_hist[-1][0]:
            t = self._pos_hist[-1][0]  # kept in time order (bisect)
        self._pos_hist.append((t, pos))
        if self._home_z is None:
            # home ground: where it sits at start; airborne at start: the map origin is the ground
            self._home_z = float(pos[2]) if (ev.landed or not ev.in_air) else 0.0
        if ev.landed and not ev.in_air and self.phase in (FINAL, RETURN) and self.link_ok:
            self._goto(LANDED, "touchdown" if self.phase == FINAL else "landed after return")
        elif self.phase == LANDED and not ev.armed and self.link_ok:
            self._goto(DISARMED, "disarmed on the ground")
        self._check_battery()

    def _on_odometry(self, ev: Odometry) -> None:
        pos = _vec(ev.position_map, 3, "odometry.position_map")
        if not math.isfinite(ev.yaw_rad):
            raise MissionInputError(f"odometry.yaw_rad: {ev.yaw_rad}")
        off = None
        if ev.lock_offset is not None:
            off = _vec(ev.lock_offset, 2, "odometry.lock_offset")
            if ev.lock_std_m is None or not (math.isfinite(ev.lock_std_m) and ev.lock_std_m > 0):
                raise MissionInputError(f"odometry.lock_std_m: {ev.lock_std_m}")
        self._odom = dataclasses.replace(ev, position_map=pos)
        if off is not None:
            self._on_lidar_lock(off, float(ev.lock_std_m), int(ev.lock_chain))

    def _on_lidar_lock(self, off: np.ndarray, std_m: float, chain: int = 0) -> None:
        c = self.cfg
        if not c.lidar_lock or self.phase != FINAL or self._site is None or self._lidar_refused:
            return
        if std_m > c.lidar_lock_max_std_m:
            self._lidar_count("unsure")
            return
        # The lock puts this sweep's LIO pose into the site's frame, so the LIO's own error of
        # the moment (its frame moves centimetres to decimetres against the autopilot's while
        # crossing, and back) is in it. What FINAL's position moves by against flying on the
        # autopilot's estimate with its offset (held since FINAL began, or live with
        # final_position "lio") is that error's share taken out: the walk alone, which changes
        # slowly, so it is what is held between measurements (none while crossing, far off or
        # over open ground) and smoothed against the estimate's white noise.
        live, held = self._lio_offset(), self._final_offset
        base = live if c.final_position == "lio" or held is None else held
        raw = off + (live[:2] - base[:2]) if live is not None and base is not None else off.copy()
        corr = self._lidar.propose(raw, chain, off)
        if corr is None:
            self._lidar_count("settling")
            return
        # what FINAL's position moves by against flying on the offset held since FINAL began
        n = float(np.linalg.norm(corr + (base[:2] - held[:2] if base is not None and held is not None else 0.0)))
        if n > c.lidar_lock_max_correction_m:
            self._lidar_count("correction_too_large")
            self._notice("warning", f"LiDAR lock would move FINAL's position {n:.2f} m: dropped, "
                                    "flying on the estimate")
            self._lidar.reset()
            self._lidar_refused = True
            return
        self._lidar_count("used")
        self._lidar.accept(corr, self.now_s)

    def _lidar_count(self, what: str) -> None:
        self.lidar_lock_counts[what] = self.lidar_lock_counts.get(what, 0) + 1

    def _on_candidates(self, ev: Candidates) -> None:
        if ev.width <= 0 or ev.height <= 0:
            raise MissionInputError(f"candidates: image size {ev.width}x{ev.height}")
        good = []
        for c in ev.candidates:
            if not _finite(c.centroid_px) or np.asarray(c.centroid_px).shape != (2,):
                self._reject("candidate", f"candidate {c.id}: bad centroid {c.centroid_px}")
                continue
            good.append(c)
        self._cands = dataclasses.replace(ev, candidates=tuple(good))

    def _on_track(self, ev: Track) -> None:
        if ev.state not in TRACK_STATES:
            raise MissionInputError(f"track.state: {ev.state!r} not in {TRACK_STATES}")
        if ev.request_id is not None and ev.request_id != self._request_id:
            return  # an answer to an older request
        if ev.state == "TRACKING" and (ev.offset_m is None or not _finite(ev.offset_m)):
            raise MissionInputError("track.offset_m: TRACKING without a finite ground offset")
        if ev.offset_map is not None and not (np.asarray(ev.offset_map).shape == (2,) and _finite(ev.offset_map)):
            self._reject("track", f"track.offset_map {ev.offset_map} is not a finite 2-vector; camera offset used")
            ev = dataclasses.replace(ev, offset_map=None)
        if ev.captured_s is not None and not (math.isfinite(ev.captured_s) and ev.captured_s <= ev.now_s):
            ev = dataclasses.replace(ev, captured_s=None)
        self._track = ev
        if ev.state == "TRACKING":
            self._tracking = True
            self._redetected = self._redetected or ev.reacquired
            if self.phase == HOLD and self._hold_kind == "track_lost":
                self._resume_from_hold(f"track reacquired{' (tracker re-detection)' if ev.reacquired else ''}")
        elif self.phase == APPROACH and (ev.state == "LOST" or (ev.state == "IDLE" and self._tracking)):
            self._tracking = False
            self._enter_hold("track_lost", resume=APPROACH, reason=f"track {ev.state}")

    def _on_sites(self, ev: LandingSites) -> None:
        sites = []
        for s in ev.sites:
            if not _finite(s.position, [s.score]) or np.asarray(s.position).shape != (3,):
                self._reject("site", f"site with bad position/score {s.position}, {s.score}")
                continue
            sites.append(self._clean_transit(dataclasses.replace(s, position=np.asarray(s.position, dtype=float))))
        target, query = ev.target, ev.target_query
        if query is not None and not (np.asarray(query).shape == (3,) and _finite(query)):
            self._reject("site", f"landing_sites target query {query} is not a finite 3-vector")
            target, query = None, None
        if target is not None and not (np.asarray(target.position).shape == (3,) and _finite(target.position,
                                                                                             [target.score])):
            self._reject("site", f"landing_sites target with bad position/score {target.position}, {target.score}")
            target, query = None, None
        if target is not None:
            target = self._clean_transit(dataclasses.replace(target, position=np.asarray(target.position, dtype=float)))
        self._sites = dataclasses.replace(ev, sites=tuple(sites), target=target,
                                          target_query=None if query is None else np.asarray(query, dtype=float))
        best = self._best_site(sites)
        if best is not None:
            self._best_known = best
        if self.phase == FINAL and self._site is not None and not self._final_blind and self.link_ok:
            self._recheck_site(self._sites)

    def _clean_transit(self, s: Site) -> Site:
        """A site whose corridor is not a finite top and start loses it (its transit climbs)."""
        if s.transit_top is None and s.transit_from is None:
            return s
        frm = None if s.transit_from is None else np.asarray(s.transit_from, dtype=float)
        if s.transit_top is None or frm is None or frm.shape != (3,) or not _finite(frm, [s.transit_top]):
            self._reject("site", f"site corridor with bad top/start {s.transit_top}, {s.transit_from}")
            return dataclasses.replace(s, transit_top=None, transit_from=None)
        return dataclasses.replace(s, transit_top=float(s.transit_top), transit_from=frm)

    def _on_hazard(self, ev: Hazard) -> None:
        pos = _vec(ev.position, 3, "hazard.position")
        if ev.kind not in HAZARD_KINDS:
            raise MissionInputError(f"hazard.kind: {ev.kind!r} not in {HAZARD_KINDS}")
        keep = ev.now_s - self.cfg.hazard_memory_s
        self._hazards = [h for h in self._hazards if h[0] >= keep][-255:]
        self._hazards.append((float(ev.now_s), pos[:2].copy(), max(0.0, float(ev.radius_m))))
        if self.phase == FINAL and self._site is not None and not self._final_blind and self.link_ok:
            d = float(np.linalg.norm(pos[:2] - self._site.position[:2]))
            if d <= self.cfg.site_clear_radius_m + max(0.0, float(ev.radius_m)):
                self._abort_final(f"{ev.kind} entered the site ({d:.1f} m from its centre)")

    def _on_alive(self, ev: ServiceAlive) -> None:
        was = self._alive.get(ev.name)
        self._alive[ev.name] = bool(ev.alive)
        if ev.name == "gcs":
            if was is None and not ev.alive:
                self._alive.pop("gcs")  # no station was ever here: nothing was lost
            elif was != ev.alive:
                self._gcs_gone_since = None if ev.alive else float(ev.now_s)
                level = "info" if ev.alive else ("warning" if self.cfg.gcs_lost_action == "return" else "info")
                self._notice(level, "ground station " + ("connected" if was is None else "back" if ev.alive else "gone"))
            return
        if ev.name == "mapping" and was is not None and was != ev.alive:
            # a restarted mapping service starts a new map in a new frame: sites of the old one
            # no longer mean anything, so none of them may be flown to
            self._sites = None
            self._best_known = None
        required = (ev.name == "vision" and self.cfg.require_vision) or (
            ev.name == "mapping" and self.cfg.require_mapping
        )
        if not required or was == ev.alive:
            return
        if not ev.alive:
            self._notice("warning", f"{ev.name} service is gone")
            if self.link_ok and (self.phase in ACTIVE and not (self.phase == FINAL and self._final_blind)):
                self._enter_hold(f"{ev.name}_lost", resume=self.phase, reason=f"{ev.name} gone")
            elif self.phase == HOLD and self._hold_kind in ("track_lost",):
                self._hold_kind = f"{ev.name}_lost"
        else:
            self._notice("info", f"{ev.name} service is {'alive' if was is None else 'back'}")
            if self.phase == HOLD and self._hold_kind in ("vision_lost", "mapping_lost") and self.link_ok:
                self._resume_from_hold(f"{ev.name} back")

    def _on_operator(self, ev: OperatorCommand) -> None:
        cmd = ev.cmd
        if cmd not in COMMANDS:
            raise MissionInputError(f"operator command {cmd!r} not in {COMMANDS}")
        if self.phase in TERMINAL:
            self._notice("info", f"operator {cmd}: ignored in {self.phase}")
            return
        if not self.link_ok:
            self._notice("warning", f"operator {cmd}: refused, the autopilot link is down")
            return
        airborne = self._airborne()
        if cmd == "abort":
            if airborne and self.phase not in (LANDED,):
                self._leave_tracking()
                self._goto(ABORTED, "operator abort", after=HOLD, climb_to=self.cfg.search_alt_m)
            elif self.phase in (PREFLIGHT, TAKEOFF):
                self._goto(ABORTED, "operator abort on the ground", after=None)
                if self._tel is not None and self._tel.armed:
                    self._emit(Disarm())
        elif cmd == "hold":
            if airborne and self.phase != HOLD:
                self._enter_hold("operator", resume=self.phase, reason="operator hold")
        elif cmd == "resume":
            if self.phase == HOLD and self._hold_kind in ("operator", "link"):
                self._resume_from_hold("operator resume")
            elif self.phase == ABORTED and self._after_abort is None and not airborne:
                self._goto(PREFLIGHT, "operator resume")
            else:
                self._notice("info", f"operator resume: nothing to resume in {self.phase}")
        elif cmd in ("approve", "reject"):
            if self.phase == SELECT and self._awaiting and self._proposed is not None:
                if cmd == "approve":
                    self._goto(FINAL, "operator approved the site", site=self._proposed)
                else:
                    self._excluded_sites.append(self._proposed.position[:2].copy())
                    self._notice("info", "operator rejected the site; choosing another")
                    self._proposed, self._awaiting = None, False
            else:
                self._notice("info", f"operator {cmd}: no site is awaiting approval")
        elif cmd == "return":
            if airborne:
                self._leave_tracking()
                self._goto(RETURN, "operator return")
        elif cmd == "land_now":
            if airborne:
                self._leave_tracking()
                self._goto(FINAL, "operator land now", site=None)
        else:  # reset_map and future commands are not the mission's
            self._notice("info", f"operator {cmd}: not a mission command")

    def _on_link_lost(self, ev: LinkLost) -> None:
        if self.link_ok:
            self.link_ok = False
            self._notice("error", f"autopilot link lost{': ' + ev.reason if ev.reason else ''}; "
                                  "not commanding the vehicle until it is back")

    def _on_link_restored(self, ev: LinkRestored) -> None:
        if self.link_ok:
            return
        self.link_ok = True
        self._link_up_since = float(ev.now_s)
        self._notice("info", "autopilot link restored")
        if self.phase not in TERMINAL and self.phase not in (PREFLIGHT, LANDED) and self._airborne():
            self._enter_hold("link", resume=self.phase if self.phase != HOLD else self._resume,
                             reason="autopilot link restored; holding for the operator")

    _HANDLERS: dict[type, Callable] = {}

    # ---- failsafes --------------------------------------------------------------------------

    def _check_battery(self) -> None:
        b = self._tel.battery if self._tel is not None else None
        if b is None or self._battery_action_done or not self._airborne() or not self.link_ok:
            return
        if self.phase in (LANDED, DISARMED, FAILED, PREFLIGHT):
            return
        if b <= self.cfg.battery_critical:
            self._battery_action_done = True
            if self.phase == FINAL and self._handover:
                return
            self._leave_tracking()
            self._goto(FINAL, f"battery critical ({b:.0%}): land in place", site=None)
        elif b <= self.cfg.battery_low:
            self._battery_action_done = self._battery_low = True
            if self.phase == FINAL:
                return  # already landing
            self._leave_tracking()
            site = self._best_known if self._best_known is not None and not self._excluded(self._best_known) else None
            if site is not None:
                self._goto(FINAL, f"battery low ({b:.0%}): landing at the best known site", site=site,
                           skip_service_check=True)
            else:
                self._goto(FINAL, f"battery low ({b:.0%}) and no known site: land in place", site=None)

    def _hold_timeout(self) -> float:
        return {
            "vision_lost": self.cfg.vision_lost_timeout_s,
            "mapping_lost": self.cfg.mapping_lost_timeout_s,
            "track_lost": self.cfg.track_lost_timeout_s,
        }.get(self._hold_kind, self.cfg.hold_timeout_s)

    def _enter_hold(self, kind: str, resume: str | None, reason: str) -> None:
        if self.phase == HOLD:
            self._hold_kind = kind  # a newer failsafe takes over the hold; resume target kept
            self.reason = reason
            self._notice("warning", f"hold: {reason}")
            return
        self._goto(HOLD, reason, kind=kind, resume=resume)

    def _resume_from_hold(self, reason: str) -> None:
        missing = self._missing_service()
        if missing is not None:
            self._hold_kind = f"{missing}_lost"
            self._notice("warning", f"cannot resume: {missing} is gone")
            return
        target = self._resume or SEARCH
        # a vision restart forgets the track: ask again for the area below (APPROACH)
        self._goto(target, reason, resumed=True, rerequest=self._hold_kind == "vision_lost")

    def _on_timeout(self) -> None:
        p, t = self.phase, self._phase_time()
        if p == APPROACH and self._approach_since is not None:
            t = self.now_s - self._approach_since
        why = f"{p} timeout ({t:.0f} s)"
        if p == PREFLIGHT:
            if self._airborne():
                self._goto(RETURN, f"{why}: {self._preflight_problem() or 'checks'} failed in the air")
            else:
                self._goto(FAILED, f"{why}: {self._preflight_problem()}")
        elif p == TAKEOFF:
            if self._airborne():
                self._emit(Land())
            elif self._tel is not None and self._tel.armed:
                self._emit(Disarm())
            self._goto(FAILED, f"{why}: takeoff did not reach {self.cfg.takeoff_alt_m} m")
        elif p == SEARCH:
            self._goto(RETURN, f"{why}: no landing-area candidate found")
        elif p == APPROACH:
            self._search_elsewhere(f"{why}: could not centre over the area")
        elif p == MAP:
            self._search_elsewhere(f"{why}: no landing site mapped")
        elif p == SELECT:
            self._search_elsewhere(f"{why}: {'no approval' if self._awaiting else 'no usable site'}")
        elif p == FINAL:
            if self._final_blind or self._site is None:
                self._emit(Land())  # keep asking the autopilot to land; nothing better to do
                self._phase_since = self.now_s
                self._notice("warning", f"{why}: still not landed, Land re-sent")
            else:
                self._abort_final(f"{why}: not landed")
        elif p == HOLD:
            self._hold_timed_out(why)
        elif p == ABORTED:
            self._goto(HOLD, f"{why}: climb not completed", kind="operator", resume=SEARCH)
        elif p == RETURN:
            self._goto(FINAL, f"{why}: landing in place", site=None)
        elif p == LANDED:
            self._emit(Disarm())
            self._phase_since = self.now_s
            self._notice("warning", f"{why}: still armed, Disarm re-sent")

    def _hold_timed_out(self, why: str) -> None:
        kind = self._hold_kind
        self._leave_tracking()
        if kind == "vision_lost":
            self._search_elsewhere(f"{why}: vision still gone, climbing to search again", force=True)
        elif kind == "mapping_lost":
            if self.cfg.mapping_lost_action == "land":
                self._goto(FINAL, f"{why}: mapping still gone, landing in place", site=None)
            else:
                self._goto(RETURN, f"{why}: mapping still gone, returning")
        elif kind == "track_lost":
            self._search_elsewhere(f"{why}: track not reacquired")
        else:
            self._goto(RETURN, f"{why}: returning")

    def _search_elsewhere(self, reason: str, force: bool = False) -> None:
        """Mark the current area as failed, climb and search on (or return after the last round,
        or with the battery low)."""
        self._leave_tracking()
        if self._target_ground_xy is not None:
            self._excluded_areas.append(self._target_ground_xy.copy())
            self._target_ground_xy = None
        if self._battery_low:  # too little left for a new search: home, where it took off
            self._goto(RETURN, f"{reason}; battery low, returning home")
            return
        if self._search_round >= self.cfg.max_search_rounds:
            self._goto(RETURN, f"{reason}; {self._search_round} search rounds done, returning")
            return
        self._search_round += 1
        self._goto(SEARCH, f"{reason}; search round {self._search_round}", skip_service_check=force)

    def _leave_tracking(self) -> None:
        if self._tracking or self.phase in (APPROACH, MAP) or (self.phase == HOLD and self._resume == APPROACH):
            self._emit(StopTrack(self._request_id))
        self._tracking = False
        self._track = None

    def _abort_final(self, reason: str) -> None:
        if self._site is not None:
            self._excluded_sites.append(self._site.position[:2].copy())
        self._notice("warning", f"landing aborted: {reason}")
        self._goto(ABORTED, reason, after=SELECT, climb_to=None)

    def _excluded(self, site: Site) -> bool:
        r = self.cfg.site_exclusion_radius_m
        xy = site.position[:2]
        if any(float(np.linalg.norm(xy - e)) <= r for e in self._excluded_sites):
            return True
        keep = self.now_s - self.cfg.hazard_memory_s
        clear = self.cfg.site_clear_radius_m
        if any(t >= keep and float(np.linalg.norm(xy - h)) <= clear + hr for t, h, hr in self._hazards):
            return True
        path = self._hazard_path()
        return path is not None and segment_distance(xy, path[0], path[1]) <= clear + path[2]

    def _hazard_path(self) -> tuple[np.ndarray, np.ndarray, float] | None:
        """(start, end, radius) of the path ahead of a hazard seen moving: from where the
        newest sighting puts it to where it walks by the time that sighting is forgotten
        (hazard_memory_s; from there, not from where it would be now: it may have stopped, as the
        simulator's walker does); None when the recent sightings are too few (5), span under 1 s,
        move slower than 0.3 m/s (a parked car: its sightings exclude it) or are not one straight
        walk."""
        w = self.cfg.hazard_track_window_s
        keep = self.now_s - self.cfg.hazard_memory_s
        recent = [h for h in self._hazards if h[0] >= keep]
        if w <= 0 or len(recent) < 5:
            return None
        t_new = max(h[0] for h in recent)
        track = [h for h in recent if h[0] >= t_new - w]
        t = np.array([h[0] for h in track]) - t_new
        if len(track) < 5 or t.max() - t.min() < 1.0:
            return None
        xy = np.array([h[1] for h in track])
        A = np.c_[np.ones_like(t), t]
        coef, *_ = np.linalg.lstsq(A, xy, rcond=None)  # (2, 2): position at t_new, velocity
        rms = float(np.sqrt(np.mean(np.sum((A @ coef - xy) ** 2, axis=1))))
        v = coef[1]
        if rms > self.cfg.hazard_track_max_rms_m or not 0.3 <= float(np.linalg.norm(v)) <= 4.0:
            return None
        # where it is by the time its newest sighting is forgotten
        return coef[0], coef[0] + v * self.cfg.hazard_memory_s, max(h[2] for h in track)

    def _best_site(self, sites) -> Site | None:
        ok = [s for s in sites if s.score >= self.cfg.min_site_score and not self._excluded(s)]
        if not ok:
            return None
        top = max(s.score for s in ok)
        equal = [s for s in ok if s.score >= self.cfg.select_equal_score_fraction * top]
        here = self._odom.position_map if self._odom is not None else None
        if here is None or len(equal) == 1:
            return max(equal, key=lambda s: s.score)
        return min(equal, key=lambda s: (float(np.hypot(*(s.position[:2] - here[:2]))), -s.score))

    def _recheck_site(self, ev: LandingSites) -> None:
        """Is the site being landed on still valid? Mapping re-tests it by name when it was told
        the target (flight/state); otherwise it must still be among the listed sites."""
        tgt = self._site.position
        r = self.cfg.site_match_radius_m
        if ev.target_query is not None and float(np.linalg.norm(ev.target_query[:2] - tgt[:2])) <= r:
            if ev.target is None:
                self._site_misses += 1
                if self._site_misses >= self.cfg.site_miss_limit:
                    self._abort_final(f"site failed the re-test: {ev.target_reason or 'unknown'} "
                                      f"({self._site_misses} updates)")
                return
            match = ev.target if float(np.linalg.norm(ev.target.position[:2] - tgt[:2])) <= r else None
        else:
            near = [(float(np.linalg.norm(s.position[:2] - tgt[:2])), s) for s in ev.sites]
            near = [(d, s) for d, s in near if d <= r]
            match = min(near, key=lambda t: t[0])[1] if near else None
        if match is None:
            self._site_misses += 1
            if self._site_misses >= self.cfg.site_miss_limit:
                self._abort_final(f"site no longer in landing_sites ({self._site_misses} updates)")
            return
        if self._site_origin is not None and float(np.linalg.norm(match.position[:2] - self._site_origin)) > r:
            # refinements may not walk the site away step by step: it stays within the match
            # radius of where it was chosen
            self._site_misses += 1
            if self._site_misses >= self.cfg.site_miss_limit:
                self._abort_final(f"site moved {np.linalg.norm(match.position[:2] - self._site_origin):.2f} m "
                                  f"from where it was chosen ({self._site_misses} updates)")
            return
        self._site_misses = 0
        if self._handover:
            return  # the autopilot is landing where it was handed over: the site stays that one
        yaw = self._site.yaw_rad
        self._site = dataclasses.replace(match, yaw_rad=yaw)  # refined position, same landing yaw

    # ---- phase entries ----------------------------------------------------------------------

    def _enter_takeoff(self, **_) -> None:
        self._emit(Arm(), Takeoff(self.cfg.takeoff_alt_m))

    def _enter_search(self, **_) -> None:
        if self._search_origin is None:
            self._search_origin = self._pos()[:2].copy()
            self._waypoints = search_waypoints(self.cfg.search_pattern, self.cfg.search_leg_m, self.cfg.search_extent_m)
            self._wp_index = 0
        self._search_yaw = self._yaw()
        self._search_climb_xy = None
        self._look_origin_xy = None

    def _enter_approach(self, resumed: bool = False, candidate: CandidateInfo | None = None,
                        ground_xy: np.ndarray | None = None, rerequest: bool = False, **_) -> None:
        if resumed:
            self._approach_v = None  # it held: the ramp starts again from its velocity
            self._rerequest_pending = rerequest
            if rerequest:
                self._tracking, self._track = False, None
                self._rerequest()
            return
        self._rerequest_pending = self._redetected = False
        self._request_id += 1
        self._tracking = False
        self._track = None
        self._target_ground_xy = ground_xy
        # drift is measured from the first tracked ground point, not the candidate's centroid:
        # a region wider than the view (its box the whole frame) or cut by the image edge has
        # its centroid up to ~20 m from its box centre at 30 m, and three evaluation flights gave
        # such areas up as "drifted" within a second of the choice (random 118, 121)
        self._approach_origin_xy = None
        self._approach_since = self.now_s
        self._approach_yaw = self._yaw()
        self._approach_v = None  # the last horizontal velocity commanded (the speed ramp)
        bbox = None if candidate is None or candidate.bbox_xywh is None else np.asarray(candidate.bbox_xywh, float)
        span = None if bbox is None or self._cands is None or ground_xy is None else \
            self._span(bbox, self._cands.width, self._cands.height)
        self._approach_fixed = span is not None
        if self._approach_fixed:
            self._notice("info", f"the area {span}: flying to its ground point without a track")
            return
        self._emit(RequestTrack(self._request_id, None if candidate is None else candidate.id,
                                None if self._cands is None else self._cands.seq, bbox))

    def _span(self, bbox: np.ndarray, width: int, height: int) -> str | None:
        """How the box lies in the frame when it is not worth tracking ("fills the view",
        "crosses the view", "is cut by the image edge"), else None."""
        c = self.cfg
        fx, fy = bbox[2] / max(width, 1), bbox[3] / max(height, 1)
        if fx >= c.approach_wide_fraction and fy >= c.approach_wide_fraction:
            return "fills the view"
        if max(fx, fy) >= c.approach_strip_fraction:
            return "crosses the view"
        if self._cut(bbox, width, height):
            return CUT_BY_EDGE
        return None

    def _cut(self, bbox: np.ndarray, width: int, height: int) -> bool:
        m = self.cfg.candidate_edge_margin_frac * width
        x, y, w, h = (float(v) for v in bbox)
        return self.cfg.approach_edge_cut and (x <= m or y <= m or x + w >= width - m or y + h >= height - m)

    def _keep_looking(self, cand: CandidateInfo, ground: np.ndarray) -> bool:
        """SEARCH's choice is cut by the image edge and worth flying on to see it whole."""
        c, cands = self.cfg, self._cands
        if cand.bbox_xywh is None or cands is None:
            return False
        bbox = np.asarray(cand.bbox_xywh, float)
        if self._span(bbox, cands.width, cands.height) != CUT_BY_EDGE:
            self._look_origin_xy = None
            return False
        pos = self._pos()[:2]
        if self._look_origin_xy is None:
            self._look_origin_xy = pos.copy()
            self._notice("info", f"candidate {cand.id} is cut by the image edge: flying on to see it whole")
        return (float(np.linalg.norm(pos - self._look_origin_xy)) < c.candidate_look_max_m
                and float(np.linalg.norm(ground - pos)) > c.waypoint_tolerance_m)

    def _rerequest(self) -> None:
        """Request the track again for the fresh candidate nearest the area being approached."""
        c = self.cfg
        if not self._fresh(self._cands, c.candidates_max_age_s) or self._target_ground_xy is None:
            return
        h = self._height()
        cands = self._cands
        m_per_px = 2.0 * max(h, 0.1) * math.tan(math.radians(c.camera_hfov_deg) / 2.0) / cands.width
        best = None
        for cand in cands.candidates:
            if priority_rank(int(cand.class_id)) >= len(LANDING_PRIORITY):
                continue
            if cand.offset_m is not None and _finite(cand.offset_m):
                off_cam = np.asarray(cand.offset_m, dtype=float)
            else:
                off_cam = (np.asarray(cand.centroid_px, float) - [cands.width / 2.0, cands.height / 2.0]) * m_per_px
            ground = self._pos()[:2] + camera_offset_to_map(off_cam, self._yaw(), self._R_cam)
            d = float(np.linalg.norm(ground - self._target_ground_xy))
            if best is None or d < best[0]:
                best = (d, cand)
        if best is None or best[0] > c.excluded_area_radius_m:
            return
        self._rerequest_pending = False
        self._request_id += 1
        cand = best[1]
        bbox = None if cand.bbox_xywh is None else np.asarray(cand.bbox_xywh, float)
        self._emit(RequestTrack(self._request_id, cand.id, cands.seq, bbox))

    def _enter_map(self, **_) -> None:
        self._hold_xy = self._pos()[:2].copy()
        self._hold_z = float(self._pos()[2])

    def _enter_select(self, **_) -> None:
        if self._tracking or self._track is not None:
            self._emit(StopTrack(self._request_id))
        self._tracking = False
        self._track = None
        self._proposed = None
        self._hold_xy = self._pos()[:2].copy()
        self._hold_z = float(self._pos()[2])

    def _enter_final(self, site: Site | None = "keep", resumed: bool = False, **_) -> None:
        if resumed:
            if self._final_blind:
                self._emit(Land())
            self._handover = self._landing_sent = False
            self._odom_bad_since = None
            return
        if site == "keep":
            site = self._site
        self._site = site
        self._final_blind = site is None
        self._handover = self._landing_sent = False
        self._lock_corr = np.zeros(2)  # a new site is mapped in the frame of now
        self._lock_refused = False
        self._lidar.reset()
        self._lidar_refused = False
        self._site_misses = 0
        self._odom_bad_since = None
        if site is None:
            self._emit(Land())
            return
        self._site_origin = np.asarray(site.position, dtype=float)[:2].copy()
        self._final_offset = self._lio_offset()  # the frame the site was chosen in
        self._final_near = self._final_transit_up = False
        self._transit_h, why = self._transit_height(site)
        if self._odom is not None and float(np.linalg.norm(np.asarray(site.position, float)[:2] - self._final_pos()[:2])
                                             ) > self.cfg.final_transit_min_dist_m:
            self._notice("info", f"transit to the site at {self._transit_h:.1f} m: {why}")
        self._frame_shift_noticed = False
        if not math.isfinite(site.yaw_rad):
            self._site = dataclasses.replace(site, yaw_rad=self._odom.yaw_rad if self._odom else self._yaw())

    def _transit_height(self, site: Site) -> tuple[float, str]:
        """The height above home to reach `site` at when it is far (see final_transit_*), and why."""
        c = self.cfg
        climb = c.final_transit_alt_m if c.final_transit_alt_m > 0 else c.search_alt_m
        h = self._height()
        if c.final_transit_level_clearance_m <= 0 or not math.isfinite(h) or h >= climb:
            return climb, "the transit altitude"
        if site.transit_top is None or site.transit_from is None or self._odom is None:
            return climb, "the way is not mapped"
        p = self._final_pos()
        off = float(np.linalg.norm(p[:2] - np.asarray(site.transit_from, float)[:2]))
        if not (off <= c.final_transit_from_tolerance_m):
            return climb, f"the mapped corridor starts {off:.1f} m away"
        below = float(p[2]) - float(site.transit_top)
        if not (below >= c.final_transit_level_clearance_m):
            return climb, f"the highest mapped point on the way is {below:.1f} m below the vehicle"
        return h, f"level, the highest mapped point on the way {below:.1f} m below the vehicle"

    def _enter_hold_phase(self, kind: str = "operator", resume: str | None = None, **_) -> None:
        self._hold_kind = kind
        self._resume = resume
        self._emit(Hold())

    def _enter_aborted(self, after: str | None = SELECT, climb_to: float | None = None, **_) -> None:
        self._after_abort = after
        if after is None:  # on the ground: nothing to fly
            return
        h = self._height()
        target = climb_to if climb_to is not None else max(self.cfg.map_alt_m, h + self.cfg.abort_climb_m)
        self._abort_target_h = min(max(target, h), self.cfg.search_alt_m)
        self._hold_xy = self._pos()[:2].copy()

    def _enter_return(self, **_) -> None:
        self._emit(ReturnToLaunch())

    def _enter_landed(self, **_) -> None:
        self._emit(Disarm())

    def _enter_failed(self, **_) -> None:
        self._notice("error", f"mission failed: {self.reason}")

    # ---- phase steps (on Tick) --------------------------------------------------------------

    def _preflight_problem(self) -> str | None:
        c = self.cfg
        if not self._fresh(self._tel, c.telemetry_max_age_s):
            return "no fresh telemetry"
        if c.require_vision and not self._alive.get("vision", False):
            return "vision not alive"
        if c.require_mapping and not self._alive.get("mapping", False):
            return "mapping not alive"
        if c.gcs_lost_action == "return" and not self._alive.get("gcs", False) and not self._airborne():
            return "no ground station"
        b = self._tel.battery
        if b is not None and b < c.min_battery_takeoff and not self._airborne():
            return f"battery {b:.0%} below {c.min_battery_takeoff:.0%}"
        return None

    def _step_preflight(self) -> None:
        if self._preflight_problem() is not None:
            return
        if self._airborne():
            self._goto(SEARCH, "checks passed, airborne at start")
        else:
            self._goto(TAKEOFF, "checks passed")

    def _step_takeoff(self) -> None:
        if self._airborne() and self._height() >= self.cfg.takeoff_alt_m - self.cfg.alt_tolerance_m:
            self._goto(SEARCH, f"takeoff done at {self._height():.1f} m")

    def _alt_hold_vz(self, target_h: float, max_up: float, max_down: float) -> float:
        vz = self.cfg.alt_hold_gain_per_s * (target_h - self._height())
        return float(min(max(vz, -max_down), max_up))

    def _velocity(self, v_map: np.ndarray, yaw_rad: float | None) -> None:
        c = self.cfg
        v = clip_velocity_map(v_map, c.max_xy_speed_m_s, c.max_up_speed_m_s, c.max_down_speed_m_s)
        self._emit(VelocitySetpoint(v, yaw_rad=yaw_rad))

    def _step_search(self) -> None:
        c = self.cfg
        if self._height() >= c.search_alt_m - c.alt_tolerance_m:
            chosen = self._choose_candidate()
            if chosen is not None:
                cand, ground = chosen
                if self._keep_looking(cand, ground):
                    self._fly_search(ground)
                    return
                self._goto(APPROACH, f"candidate {cand.id} (class {cand.class_id}) chosen", candidate=cand,
                           ground_xy=ground)
                return
            self._look_origin_xy = None
        if self._wp_index >= len(self._waypoints):
            self._goto(RETURN, "search pattern flown without a candidate")
            return
        wp = self._search_origin + self._waypoints[self._wp_index]
        pos = self._pos()
        if float(np.linalg.norm(pos[:2] - wp)) <= c.waypoint_tolerance_m and abs(self._height() - c.search_alt_m) <= c.alt_tolerance_m * 2:
            self._wp_index += 1
            if self._wp_index >= len(self._waypoints):
                return
            wp = self._search_origin + self._waypoints[self._wp_index]
        if self._height() < c.search_alt_m - c.alt_tolerance_m:
            # below the search altitude (a search after a failed approach starts low): climb in
            # place first; a diagonal climb flew into a 12 m tree crown in the evaluation
            if self._search_climb_xy is None:
                self._search_climb_xy = pos[:2].copy()
            wp = self._search_climb_xy
        else:
            self._search_climb_xy = None
        self._fly_search(wp)

    def _fly_search(self, wp: np.ndarray) -> None:
        """Towards a ground point (map x, y) at search altitude, the search's yaw."""
        c = self.cfg
        v_xy = clip_norm(c.search_xy_gain_per_s * (wp - self._pos()[:2]), c.max_xy_speed_m_s)
        vz = self._alt_hold_vz(c.search_alt_m, c.max_up_speed_m_s, c.max_down_speed_m_s)
        self._velocity(np.array([v_xy[0], v_xy[1], vz]), self._search_yaw)

    def _choose_candidate(self) -> tuple[CandidateInfo, np.ndarray] | None:
        c = self.cfg
        if not self._fresh(self._cands, c.candidates_max_age_s) or self._tel is None:
            return None
        cands = self._cands
        h = cands.altitude_m if cands.altitude_m is not None and math.isfinite(cands.altitude_m) else self._height()
        if not math.isfinite(h) or h <= 0:
            return None
        m_per_px = 2.0 * h * math.tan(math.radians(c.camera_hfov_deg) / 2.0) / cands.width
        pos_xy = self._pos()[:2]
        best = None
        for cand in cands.candidates:
            rank = priority_rank(int(cand.class_id))
            if rank >= len(LANDING_PRIORITY):
                continue
            if cand.area_m2 is not None and math.isfinite(cand.area_m2):
                area = float(cand.area_m2)
                if area < c.candidate_min_area_m2:
                    continue
            else:
                if cand.area_px < c.candidate_min_area_px:
                    continue
                area = float(cand.area_px) * m_per_px * m_per_px
            if cand.offset_m is not None and _finite(cand.offset_m):
                off_cam = np.asarray(cand.offset_m, dtype=float)
            else:
                centre = np.array([cands.width / 2.0, cands.height / 2.0])
                off_cam = (np.asarray(cand.centroid_px, dtype=float) - centre) * m_per_px
            off_map = camera_offset_to_map(off_cam, self._yaw(), self._R_cam)
            ground = pos_xy + off_map
            if any(float(np.linalg.norm(ground - e)) <= c.excluded_area_radius_m for e in self._excluded_areas):
                continue
            dist = float(np.linalg.norm(off_map))
            utility = area / (1.0 + dist / c.candidate_distance_scale_m)
            key = (rank, -utility)
            if best is None or key < best[0]:
                best = (key, cand, ground)
        return None if best is None else (best[1], best[2])

    def _step_approach(self) -> None:
        c = self.cfg
        tr = self._track
        if self._approach_fixed:  # the area fills or crosses the view: its ground point, no track
            self._approach_to(self._target_ground_xy - self._pos()[:2])
            return
        if self._rerequest_pending:
            self._rerequest()
        if tr is None or tr.state != "TRACKING" or not self._fresh(tr, c.track_max_age_s):
            self._velocity(np.zeros(3), self._approach_yaw)  # wait for the tracker, hovering
            self._approach_v = None  # and speed up again from the vehicle's velocity
            return
        before = self._target_ground_xy
        if tr.offset_map is not None:  # a fixed ground point: latency and tilt taken out
            self._target_ground_xy = self._pos_at(tr.captured_s)[:2] + np.asarray(tr.offset_map, float)
            off_map = self._target_ground_xy - self._pos()[:2]
        else:  # nadir approximation, as of now
            off_map = camera_offset_to_map(tr.offset_m, self._yaw(), self._R_cam)
            self._target_ground_xy = self._pos()[:2] + off_map
        if self._redetected:
            self._redetected = False
            jump = None if before is None else float(np.linalg.norm(self._target_ground_xy - before))
            if jump is not None and jump > c.approach_redetect_max_jump_m:
                self._target_ground_xy = before
                self._notice("warning", f"the tracker re-detected the area {jump:.0f} m from where it was: "
                                        "requesting the track again on the candidate nearest it")
                self._tracking, self._track = False, None
                self._rerequest_pending = True
                self._rerequest()
                self._velocity(np.zeros(3), self._approach_yaw)
                return
        if self._approach_origin_xy is None:
            self._approach_origin_xy = self._target_ground_xy.copy()
        drift = float(np.linalg.norm(self._target_ground_xy - self._approach_origin_xy))
        if drift > c.approach_max_drift_m:
            self._target_ground_xy = self._approach_origin_xy  # exclude where the area was chosen
            self._search_elsewhere(f"track drifted {drift:.0f} m from the chosen area")
            return
        self._approach_to(off_map)

    def _approach_to(self, off_map: np.ndarray) -> None:
        """Fly towards a ground offset (map axes), descending once near it; MAP when centred."""
        c = self.cfg
        v_xy = self._approach_ramp(clip_norm(c.approach_gain_per_s * off_map, c.approach_max_xy_speed_m_s))
        err = float(np.linalg.norm(off_map))
        h = self._height()
        if err <= c.approach_descent_gate_m:
            vz = self._alt_hold_vz(c.map_alt_m, c.max_up_speed_m_s, c.approach_descent_speed_m_s)
        else:
            vz = 0.0
        if abs(h - c.map_alt_m) <= c.alt_tolerance_m and err <= c.approach_center_tolerance_m:
            self._goto(MAP, f"centred over the area ({err:.2f} m) at {h:.1f} m")
            return
        self._velocity(np.array([v_xy[0], v_xy[1], vz]), self._approach_yaw)

    def _approach_ramp(self, v_xy: np.ndarray) -> np.ndarray:
        """The commanded horizontal velocity, its speed towards the area raised at most
        approach_max_accel_m_s2 above the last command's (the vehicle's own velocity at the
        approach's first command). Always in the servo's direction: motion elsewhere (a look at
        another candidate) is not kept, and slowing down is not limited."""
        a = self.cfg.approach_max_accel_m_s2
        speed = float(np.linalg.norm(v_xy))
        if a <= 0.0 or speed <= 0.0:
            self._approach_v = (np.asarray(v_xy, float).copy(), self.now_s)
            return v_xy
        if self._approach_v is None:
            v0 = self._tel.velocity_map[:2] if self._tel is not None else np.zeros(2)
            self._approach_v = (np.asarray(v0, float).copy() if _finite(v0) else np.zeros(2), self.now_s)
        v_prev, t_prev = self._approach_v
        d = v_xy / speed
        dt = min(max(self.now_s - t_prev, 0.0), 0.5)
        v_xy = d * min(speed, max(0.0, float(np.dot(v_prev, d))) + a * dt)
        self._approach_v = (v_xy.copy(), self.now_s)
        return v_xy

    def _hold_here_velocity(self, descend_to_h: float | None = None, speed_m_s: float = 0.0) -> np.ndarray:
        """Velocity (3,) holding the phase's entry xy; height held at entry, or (with
        ``descend_to_h``) descending at ``speed_m_s`` down to that height, then held."""
        c = self.cfg
        v_xy = clip_norm(c.map_hold_gain_per_s * (self._hold_xy - self._pos()[:2]), c.max_xy_speed_m_s)
        h = self._height()
        if descend_to_h is None or speed_m_s <= 0.0:
            vz = self._alt_hold_vz(self._hold_z - (self._home_z or 0.0), c.max_up_speed_m_s, c.max_down_speed_m_s)
        elif h > descend_to_h:
            vz = -min(speed_m_s, c.alt_hold_gain_per_s * (h - descend_to_h))
        else:
            vz = self._alt_hold_vz(descend_to_h, c.max_up_speed_m_s, c.max_down_speed_m_s)
        return np.array([v_xy[0], v_xy[1], vz])

    def _step_map(self) -> None:
        c = self.cfg
        s = self._sites
        if self._phase_time() >= c.map_min_time_s and self._fresh(s, c.sites_max_age_s):
            usable = self._best_site(s.sites) is not None
            if usable or s.n_map_points >= c.map_min_points:
                self._goto(SELECT, f"map ready: {len(s.sites)} sites, {s.n_map_points} points")
                return
        self._velocity(self._hold_here_velocity(c.map_min_alt_m, c.map_descent_speed_m_s), self._yaw())

    def _step_select(self) -> None:
        c = self.cfg
        if self._proposed is None:
            s = self._sites
            best = self._best_site(s.sites) if self._fresh(s, c.sites_max_age_s) else None
            if best is None and self._battery_low and s is not None and s.now_s > self._phase_since:
                # a site list made since SELECT began has nothing usable: no waiting out the timeout
                self._goto(RETURN, "no usable site; battery low, returning home")
                return
            if best is not None:
                if not c.require_approval:
                    self._goto(FINAL, f"site chosen (score {best.score:.3g})", site=best)
                    return
                self._proposed, self._awaiting = best, True
                self._phase_since = self.now_s  # the approval timeout counts from the proposal
                p = best.position
                self._notice("info", f"site at ({p[0]:.1f}, {p[1]:.1f}) score {best.score:.3g} awaits approval")
        self._velocity(self._hold_here_velocity(), self._yaw())

    def _step_final(self) -> None:
        c = self.cfg
        if self._final_blind or (self._handover and self._landing_sent):
            return  # the autopilot is landing; telemetry tells when it is down
        if self._handover and self.now_s - self._handover_since > c.touchdown_timeout_s:
            self._landing_sent = True
            self._notice("warning", f"no touchdown {c.touchdown_timeout_s:.0f} s after the handover height: "
                                    "handing the landing to the autopilot")
            self._emit(Land())
            return
        if not self._odom_ok():
            if self._handover:  # cannot steer without odometry this low: the autopilot lands where it is
                self._landing_sent = True
                self._notice("warning", "odometry stale or degenerate below the handover height: "
                                        "handing the landing to the autopilot")
                self._emit(Land())
                return
            if self._odom_bad_since is None:
                self._odom_bad_since = self.now_s
                self._notice("warning", "odometry stale or degenerate in FINAL: holding")
            if self.now_s - self._odom_bad_since > c.odometry_lost_timeout_s:
                self._abort_final(f"odometry unusable for {self.now_s - self._odom_bad_since:.1f} s")
                return
            self._velocity(np.zeros(3), self._site.yaw_rad)
            return
        self._odom_bad_since = None
        self._check_final_offset()
        p = self._final_pos()
        err = self._site.position[:2] - p[:2]
        dist = float(np.linalg.norm(err))
        h = float(p[2] - self._site.position[2])
        v_xy = clip_norm(c.final_xy_gain_per_s * err, c.final_max_xy_speed_m_s)
        if not self._final_near and dist > c.final_transit_min_dist_m:
            th = self._transit_h
            vz = self._alt_hold_vz(th, c.max_up_speed_m_s, c.max_down_speed_m_s)
            if not self._final_transit_up and self._height() < th - c.alt_tolerance_m:
                self._velocity(np.array([0.0, 0.0, vz]), self._site.yaw_rad)  # climb in place first
                return
            self._final_transit_up = True
            self._velocity(np.array([v_xy[0], v_xy[1], vz]), self._site.yaw_rad)
            return
        self._final_near = True
        if (not self._lock_active and not self._lock_refused and 0 < h <= c.ground_lock_max_height_m
                and dist <= final_xy_tolerance_m(h, c)
                and float(np.linalg.norm(self._tel.velocity_map[:2])) <= c.ground_lock_max_speed_m_s):
            self._start_ground_lock()
        if self._handover:  # touchdown under offboard: on the site until the land detector
            self._touchdown_setpoint(p)
            return
        if dist <= final_xy_tolerance_m(h, c):
            if h <= c.land_handover_height_m:
                self._handover, self._handover_since = True, self.now_s
                if c.touchdown == "autopilot":
                    self._landing_sent = True
                    self._notice("info", f"handing touchdown to the autopilot at {h:.2f} m, {dist:.2f} m off")
                    self._emit(Land())
                    return
                self._notice("info", f"touching down under offboard from {h:.2f} m, {dist:.2f} m off")
                self._touchdown_setpoint(p)
                return
            vz = -descent_speed_m_s(h, c)
        else:
            vz = 0.0
        self._velocity(np.array([v_xy[0], v_xy[1], vz]), self._site.yaw_rad)

    def _touchdown_setpoint(self, p_final: np.ndarray) -> None:
        """A position setpoint (autopilot frame) on the site, led by touchdown_xy_gain x the
        vehicle's offset from it, its height a lead below the vehicle."""
        c = self.cfg
        ap = self._pos()
        site_ap = np.asarray(self._site.position[:2], float) - (p_final[:2] - ap[:2])  # as the autopilot sees it
        self._emit(PositionSetpoint(touchdown_setpoint(site_ap, ap, c), yaw_rad=self._site.yaw_rad))

    def _step_hold(self) -> None:
        # the autopilot holds (Hold sent on entry); a hold for a link that came back ends once
        # the link has stayed up link_resume_after_s
        c = self.cfg
        if (self._hold_kind == "link" and c.link_resume_after_s > 0 and self.link_ok
                and self.now_s - self._link_up_since >= c.link_resume_after_s):
            self._resume_from_hold(f"autopilot link up for {c.link_resume_after_s:.0f} s")

    def _step_aborted(self) -> None:
        c = self.cfg
        if self._height() >= self._abort_target_h - c.alt_tolerance_m:
            nxt = self._after_abort
            if nxt == HOLD:
                self._goto(HOLD, f"abort climb done at {self._height():.1f} m", kind="operator", resume=SEARCH)
            else:
                self._goto(SELECT, f"abort climb done at {self._height():.1f} m; choosing another site")
            return
        pos = self._pos()
        v_xy = clip_norm(c.map_hold_gain_per_s * (self._hold_xy - pos[:2]), c.max_xy_speed_m_s)
        self._velocity(np.array([v_xy[0], v_xy[1], c.max_up_speed_m_s]), self._yaw())


# Tables (filled after the class body so the methods exist).
Mission._HANDLERS = {
    Tick: Mission._on_tick,
    Telemetry: Mission._on_telemetry,
    Odometry: Mission._on_odometry,
    Candidates: Mission._on_candidates,
    Track: Mission._on_track,
    LandingSites: Mission._on_sites,
    Hazard: Mission._on_hazard,
    ServiceAlive: Mission._on_alive,
    OperatorCommand: Mission._on_operator,
    LinkLost: Mission._on_link_lost,
    LinkRestored: Mission._on_link_restored,
    GroundLock: Mission._on_ground_lock,
}
Mission._ENTER = {
    TAKEOFF: Mission._enter_takeoff,
    SEARCH: Mission._enter_search,
    APPROACH: Mission._enter_approach,
    MAP: Mission._enter_map,
    SELECT: Mission._enter_select,
    FINAL: Mission._enter_final,
    HOLD: Mission._enter_hold_phase,
    ABORTED: Mission._enter_aborted,
    RETURN: Mission._enter_return,
    LANDED: Mission._enter_landed,
    FAILED: Mission._enter_failed,
}
Mission._STEP = {
    PREFLIGHT: Mission._step_preflight,
    TAKEOFF: Mission._step_takeoff,
    SEARCH: Mission._step_search,
    APPROACH: Mission._step_approach,
    MAP: Mission._step_map,
    SELECT: Mission._step_select,
    FINAL: Mission._step_final,
    HOLD: Mission._step_hold,
    ABORTED: Mission._step_aborted,
}
