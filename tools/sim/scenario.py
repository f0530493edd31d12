"""Scenario files: a TOML description of a simulated world, its sensors and a seed.

A scenario is parsed into a validated `Scenario` (pydantic). Unknown keys and wrong types are
rejected with a `ScenarioError` naming the offending key. The same file and seed always give the
same world and the same sensor data (see `world.SimWorld` and `sensors`).

    scn = load_scenario("default")                 # a name from tools/sim/scenarios/
    scn = load_scenario("path/to/file.toml", seed=3, overrides={"world": {"size_m": 60}})

Two kinds of scenario exist: `kind = "fixed"` (the features are listed in `[[features]]`) and
`kind = "random"` (features are drawn from the seed by the `[random]` generator, then the listed
features are added on top). `Scenario.resolved()` returns the equivalent fixed scenario, which is
what a run should write next to its outputs.
"""

from __future__ import annotations

import copy
import logging
import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

logger = logging.getLogger(__name__)

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"

TerrainName = Literal["paved", "hard_land", "grass", "sand", "water"]
LandName = Literal["paved", "hard_land", "grass", "sand"]
Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]


class ScenarioError(ValueError):
    """A scenario file that cannot be read or is invalid; the message names the key."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", populate_by_name=True, frozen=True)


# --------------------------------------------------------------------------------------------
# World, start, search area, ground-truth limits, lighting
# --------------------------------------------------------------------------------------------
class WorldConfig(_Model):
    size_m: float = Field(200.0, ge=10.0, le=2000.0, description="side of the square world")
    center_m: Vec2 = (0.0, 0.0)
    resolution_m: float = Field(0.25, gt=0.0, le=2.0, description="terrain grid spacing")
    base_class: LandName = "grass"
    relief_m: float = Field(0.4, ge=0.0, le=20.0, description="amplitude of gentle undulation")
    relief_wavelength_m: float = Field(50.0, gt=1.0)
    patch_class: LandName | None = "hard_land"
    patch_fraction: float = Field(0.08, ge=0.0, le=1.0)
    clear_start_radius_m: float = Field(5.0, ge=0.0, description="scattered objects keep out of it")
    label_supersample: int = Field(4, ge=1, le=8, description="class raster is this many times finer than the mesh")

    @model_validator(mode="after")
    def _grid_size(self) -> WorldConfig:
        n = self.size_m / self.resolution_m
        if n > 4000:
            raise ValueError(f"size_m / resolution_m = {n:.0f} cells per side; at most 4000 (coarsen resolution_m)")
        return self


class StartConfig(_Model):
    x_m: float = 0.0
    y_m: float = 0.0
    yaw_deg: float = 0.0


class SearchConfig(_Model):
    center_m: Vec2 = (0.0, 0.0)
    radius_m: float = Field(80.0, gt=0.0)


class LandingLimits(_Model):
    """Ground-truth limits that make a site safe (used by `SimWorld.is_safe_landing`)."""

    footprint_radius_m: float = Field(1.0, gt=0.0, le=20.0)
    max_slope_deg: float = Field(10.0, ge=0.0, le=90.0)
    max_roughness_m: float = Field(0.03, ge=0.0, description="max |height - best plane| in footprint")


class LightingConfig(_Model):
    sun_elevation_deg: float = Field(55.0, ge=1.0, le=90.0)
    sun_azimuth_deg: float = 135.0  # from +x (east) towards +y (north)
    ambient: float = Field(0.35, ge=0.0, le=1.0)
    brightness: float = Field(1.0, gt=0.0, le=4.0)
    cloud_shadow: float = Field(0.25, ge=0.0, le=0.9, description="depth of soft cloud shadows")
    shadows: bool = True


# --------------------------------------------------------------------------------------------
# Sensors
# --------------------------------------------------------------------------------------------
class MountConfig(_Model):
    xyz_m: Vec3 = (0.0, 0.0, -0.05)
    rpy_deg: Vec3 = (0.0, 0.0, 0.0)


class CameraConfig(_Model):
    """Pinhole colour camera; default close to a RealSense D435i colour stream, pointing down.

    The mount's rpy rotates the camera about body axes (FLU) starting from the nadir mount (optical
    axis = body -z, image top = body forward); pitch -20 deg tilts the view 20 deg forward.
    """

    # 424x240 is a native D435i colour mode with its 69 x 42 deg field of view; it renders in
    # ~40 ms of CPU on the 2-core dev machine, so 10 Hz leaves room for the LiDAR and services
    # (640x384 takes ~110 ms of CPU: over one core at 10 Hz). Dataset mode can ask for more.
    width: int = Field(424, ge=8, le=8192)
    height: int = Field(240, ge=8, le=8192)
    hfov_deg: float = Field(69.0, gt=1.0, lt=179.0)
    fx: float | None = Field(None, gt=0.0)
    fy: float | None = Field(None, gt=0.0)
    cx: float | None = None
    cy: float | None = None
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    rate_hz: float = Field(10.0, gt=0.0, le=1000.0)
    noise_std: float = Field(2.0, ge=0.0, description="per-pixel sensor noise, 8-bit counts")
    frame_id: str = "camera"
    mount: MountConfig = MountConfig()


class LidarConfig(_Model):
    """Spinning hemispherical LiDAR like a RoboSense Bpearl (32 beams, 360 x 90 deg).

    Beam elevations run from elevation_min_deg (sensor equator) to elevation_max_deg (the dome's
    axis, sensor +z). The default mount (roll 180 deg) points the dome down.
    """

    n_beams: int = Field(32, ge=1, le=512)
    n_columns: int = Field(1800, ge=4, le=36000)
    elevation_min_deg: float = Field(0.0, ge=-90.0, le=90.0)
    elevation_max_deg: float = Field(90.0, ge=-90.0, le=90.0)
    rate_hz: float = Field(10.0, gt=0.0, le=100.0)
    range_min_m: float = Field(0.1, ge=0.0)
    range_max_m: float = Field(100.0, gt=0.0)
    range_noise_m: float = Field(0.03, ge=0.0)
    intensity_noise: float = Field(3.0, ge=0.0)
    water_return_probability: float = Field(0.05, ge=0.0, le=1.0)
    frame_id: str = "lidar"
    mount: MountConfig = MountConfig(xyz_m=(0.0, 0.0, -0.10), rpy_deg=(180.0, 0.0, 0.0))

    @model_validator(mode="after")
    def _check(self) -> LidarConfig:
        if self.elevation_max_deg <= self.elevation_min_deg:
            raise ValueError("elevation_max_deg must be above elevation_min_deg")
        if self.range_max_m <= self.range_min_m:
            raise ValueError("range_max_m must be above range_min_m")
        return self


class ImuConfig(_Model):
    """IMU at the body origin, axes = body FLU. Densities as in PX4's Gazebo ADIS16448 model."""

    rate_hz: float = Field(200.0, gt=0.0, le=10000.0)
    gravity_mps2: float = Field(9.80665, gt=0.0)
    accel_noise_density: float = Field(4.0e-3, ge=0.0, description="m/s^2/sqrt(Hz)")
    accel_random_walk: float = Field(6.0e-3, ge=0.0, description="m/s^3/sqrt(Hz)")
    accel_bias_init_mps2: float = Field(0.02, ge=0.0, description="std of the turn-on bias")
    gyro_noise_density: float = Field(3.39e-4, ge=0.0, description="rad/s/sqrt(Hz)")
    gyro_random_walk: float = Field(3.88e-5, ge=0.0, description="rad/s^2/sqrt(Hz)")
    gyro_bias_init_radps: float = Field(1.0e-3, ge=0.0)
    frame_id: str = "body"


# --------------------------------------------------------------------------------------------
# Features
# --------------------------------------------------------------------------------------------
class _ShapeMixin(_Model):
    """A region: a rectangle (center_m + size_m + yaw_deg), a circle (center_m + radius_m) or a polygon."""

    center_m: Vec2 | None = None
    size_m: Vec2 | None = Field(None, description="(along local x, along local y)")
    yaw_deg: float = 0.0
    radius_m: float | None = Field(None, gt=0.0)
    polygon_m: list[Vec2] | None = None

    @model_validator(mode="after")
    def _one_shape(self) -> Any:
        given = [k for k in ("size_m", "radius_m", "polygon_m") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(f"give exactly one of size_m, radius_m, polygon_m (got {given or 'none'})")
        if self.polygon_m is None and self.center_m is None:
            raise ValueError("center_m is required with size_m or radius_m")
        if self.polygon_m is not None and len(self.polygon_m) < 3:
            raise ValueError("polygon_m needs at least 3 points")
        if self.size_m is not None and min(self.size_m) <= 0:
            raise ValueError("size_m must be positive")
        return self


class PadFeature(_ShapeMixin):
    """A flat landable patch (landing pad, yard); flattened to its mean ground height."""

    type: Literal["pad"]
    cls: LandName = Field("paved", alias="class")
    height_offset_m: float = 0.0
    blend_m: float = Field(1.5, ge=0.0)


class AreaFeature(_ShapeMixin):
    """A region of another terrain class (dirt, sand, grass, paved yard); optionally flattened."""

    type: Literal["area"]
    cls: LandName = Field(alias="class")
    flat: bool = False
    blend_m: float = Field(1.5, ge=0.0)


class RoadFeature(_Model):
    type: Literal["road"]
    points_m: list[Vec2] = Field(min_length=2)
    width_m: float = Field(6.0, gt=0.0)
    cls: LandName = Field("paved", alias="class")
    blend_m: float = Field(1.5, ge=0.0)


class WaterFeature(_ShapeMixin):
    """Flat water (not landable) at its lowest ground height plus level_offset_m."""

    type: Literal["water"]
    level_offset_m: float = -0.15
    blend_m: float = Field(3.0, ge=0.0)


class RampFeature(_Model):
    """An inclined plane rising along yaw_deg through the ground height at its centre."""

    type: Literal["ramp"]
    center_m: Vec2
    size_m: Vec2 = Field(description="(length along the slope, width)")
    yaw_deg: float = 0.0
    slope_deg: float = Field(ge=-60.0, le=60.0)
    cls: LandName = Field("paved", alias="class")
    blend_m: float = Field(1.5, ge=0.0)


class HillFeature(_Model):
    type: Literal["hill"]
    center_m: Vec2
    radius_m: float = Field(gt=0.0)
    height_m: float
    cls: LandName | None = Field(None, alias="class")


class RoughFeature(_ShapeMixin):
    """Terrain that looks flat from above but carries bumps, rocks and kerbs of 5 to 15 cm."""

    type: Literal["rough"]
    cls: LandName = Field("paved", alias="class")
    bump_height_m: Vec2 = (0.05, 0.15)
    bump_radius_m: Vec2 = (0.15, 0.4)
    bumps_per_m2: float = Field(0.6, ge=0.0, le=50.0)
    kerbs: int = Field(2, ge=0, le=100)
    kerb_height_m: float = Field(0.12, ge=0.0, le=1.0)
    kerb_width_m: float = Field(0.3, gt=0.0)
    flat: bool = True
    blend_m: float = Field(1.0, ge=0.0)


class TreeFeature(_Model):
    type: Literal["tree"]
    position_m: Vec2
    height_m: float = Field(8.0, gt=0.5, le=60.0)
    crown_radius_m: float = Field(2.5, gt=0.1, le=20.0)
    trunk_radius_m: float = Field(0.25, gt=0.01, le=3.0)
    form: Literal["broadleaf", "conifer"] = "broadleaf"


class BushFeature(_Model):
    type: Literal["bush"]
    position_m: Vec2
    radius_m: float = Field(1.0, gt=0.05, le=10.0)
    height_m: float = Field(1.0, gt=0.05, le=10.0)


class BuildingFeature(_Model):
    type: Literal["building"]
    center_m: Vec2
    size_m: Vec3 = Field((10.0, 8.0, 6.0), description="(x, y, height) before yaw")
    yaw_deg: float = 0.0
    roof: Literal["flat", "gable"] = "flat"


class CarFeature(_Model):
    type: Literal["car"]
    center_m: Vec2
    yaw_deg: float = 0.0
    size_m: Vec3 = (4.5, 1.8, 1.5)


class PersonFeature(_Model):
    type: Literal["person"]
    position_m: Vec2
    yaw_deg: float = 0.0
    height_m: float = Field(1.75, gt=0.3, le=2.5)


class ObstacleFeature(_Model):
    type: Literal["obstacle"]
    center_m: Vec2
    size_m: Vec3 = (0.5, 0.5, 0.5)
    yaw_deg: float = 0.0
    shape: Literal["box", "cylinder", "cone", "rock"] = "box"


ScatterObject = Literal["tree", "conifer", "bush", "car", "person", "obstacle", "rock", "building"]


class ScatterFeature(_ShapeMixin):
    """`count` objects of one kind at random places inside the region, drawn from the seed.

    Places on a terrain class listed in `avoid` (checked after terrain is built) are skipped.
    """

    type: Literal["scatter"]
    object: ScatterObject
    count: int = Field(ge=0, le=100000)
    min_spacing_m: float = Field(1.0, ge=-50.0, description="gap between objects; negative lets them overlap")
    avoid: list[TerrainName] = ["water", "paved"]


class WalkerFeature(_Model):
    """A person walking along a polyline at constant speed (pose is a function of time)."""

    type: Literal["walker"]
    path_m: list[Vec2] = Field(min_length=2)
    speed_mps: float = Field(1.4, gt=0.0, le=20.0)
    height_m: float = Field(1.75, gt=0.3, le=2.5)
    mode: Literal["pingpong", "loop", "once"] = "pingpong"  # once: walk the path, stand at its end
    start_s: float = 0.0


Feature = Annotated[
    Union[
        PadFeature,
        AreaFeature,
        RoadFeature,
        WaterFeature,
        RampFeature,
        HillFeature,
        RoughFeature,
        TreeFeature,
        BushFeature,
        BuildingFeature,
        CarFeature,
        PersonFeature,
        ObstacleFeature,
        ScatterFeature,
        WalkerFeature,
    ],
    Field(discriminator="type"),
]

TERRAIN_FEATURES = ("pad", "area", "road", "water", "ramp", "hill", "rough")


class RandomConfig(_Model):
    """Counts (min, max inclusive) of what the random generator places; all drawn from the seed."""

    pads: tuple[int, int] = (1, 3)
    pad_size_m: Vec2 = (6.0, 16.0)
    roads: tuple[int, int] = (0, 2)
    areas: tuple[int, int] = (1, 5)
    water: tuple[int, int] = (0, 2)
    ramps: tuple[int, int] = (0, 2)
    rough: tuple[int, int] = (0, 2)
    hills: tuple[int, int] = (0, 3)
    trees: tuple[int, int] = (10, 80)
    forests: tuple[int, int] = (0, 2)
    bushes: tuple[int, int] = (5, 40)
    buildings: tuple[int, int] = (0, 6)
    cars: tuple[int, int] = (0, 8)
    people: tuple[int, int] = (0, 6)
    obstacles: tuple[int, int] = (0, 12)
    walkers: tuple[int, int] = (0, 1)
    base_classes: list[LandName] = ["grass", "grass", "hard_land", "sand"]

    @model_validator(mode="after")
    def _ordered(self) -> RandomConfig:
        for name, value in self:
            if isinstance(value, tuple) and len(value) == 2 and value[0] > value[1]:
                raise ValueError(f"{name}: min {value[0]} above max {value[1]}")
        return self


class Scenario(_Model):
    name: str = ""
    description: str = ""
    seed: int = Field(0, ge=0, le=2**63 - 1)
    kind: Literal["fixed", "random"] = "fixed"
    world: WorldConfig = WorldConfig()
    start: StartConfig = StartConfig()
    search: SearchConfig = SearchConfig()
    landing: LandingLimits = LandingLimits()
    lighting: LightingConfig = LightingConfig()
    camera: CameraConfig = CameraConfig()
    lidar: LidarConfig = LidarConfig()
    imu: ImuConfig = ImuConfig()
    random: RandomConfig = RandomConfig()
    features: list[Feature] = []

    def rng(self, stream: str) -> np.random.Generator:
        """A generator for one named stream of this scenario's seed (streams are independent)."""
        return stream_rng(self.seed, stream)

    def resolved(self) -> Scenario:
        """The equivalent fixed scenario: random features drawn from the seed and listed."""
        if self.kind == "fixed":
            return self
        world, features = generate_random_features(self)
        return self.model_copy(update={"kind": "fixed", "world": world, "features": features + list(self.features)})

    def to_dict(self) -> dict[str, Any]:
        """A TOML/JSON-ready dict (keys as in the file, `class` not `cls`)."""
        return self.model_dump(mode="json", by_alias=True, exclude_none=True)


def stream_rng(seed: int, stream: str) -> np.random.Generator:
    """A numpy Generator from (seed, stream name); deterministic across runs and platforms."""
    key = [int(b) for b in stream.encode()]
    return np.random.default_rng(np.random.SeedSequence([int(seed) & (2**63 - 1), *key]))


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------
def available_scenarios() -> list[str]:
    """Names of the scenario files shipped in tools/sim/scenarios/."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def _resolve_path(path_or_name: str | Path) -> Path:
    p = Path(path_or_name)
    if p.suffix == ".toml" or p.is_file() or len(p.parts) > 1:
        if not p.is_file():
            raise ScenarioError(f"scenario file not found: {p}")
        return p
    candidate = SCENARIO_DIR / f"{p.name}.toml"
    if not candidate.exists():
        raise ScenarioError(f"no scenario named {str(path_or_name)!r}; available: {', '.join(available_scenarios())}")
    return candidate


def _deep_merge(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in overrides.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _key_path(loc: tuple[Any, ...], data: Any) -> str:
    """`('features', 2, 'pad', 'size_m')` -> `features[2].size_m` (the union tag dropped)."""
    parts: list[str] = []
    node = data
    skip_tag = False
    for item in loc:
        if skip_tag:
            skip_tag = False
            if isinstance(node, dict) and item == node.get("type"):
                continue
        if isinstance(item, int):
            parts.append(f"[{item}]")
            node = node[item] if isinstance(node, list) and 0 <= item < len(node) else None
            skip_tag = True
        else:
            parts.append(("." if parts else "") + str(item))
            node = node.get(item) if isinstance(node, dict) else None
    return "".join(parts) or "(top level)"


def _format_errors(err: ValidationError, data: dict[str, Any], source: str) -> str:
    lines = []
    for e in err.errors():
        key = _key_path(tuple(e["loc"]), data)
        if e["type"] == "extra_forbidden":
            lines.append(f"unknown key '{key}'")
        elif e["type"] == "missing":
            lines.append(f"missing key '{key}'")
        else:
            got = e.get("input")
            got_s = "" if isinstance(got, dict) else f" (got {got!r})"
            lines.append(f"key '{key}': {e['msg']}{got_s}")
    return f"invalid scenario {source}: " + "; ".join(lines)


def parse_scenario(
    data: dict[str, Any],
    seed: int | None = None,
    overrides: dict[str, Any] | None = None,
    source: str = "<dict>",
) -> Scenario:
    """Validate a scenario dict (as read from TOML). Raises ScenarioError naming the bad key."""
    if overrides:
        data = _deep_merge(data, overrides)
    if seed is not None:
        data = {**data, "seed": int(seed)}
    try:
        return Scenario.model_validate(data)
    except ValidationError as e:
        raise ScenarioError(_format_errors(e, data, source)) from e


def load_scenario(
    path: str | Path, seed: int | None = None, overrides: dict[str, Any] | None = None
) -> Scenario:
    """Read a scenario by file path or by name (`"default"` -> tools/sim/scenarios/default.toml).

    seed: replaces the file's seed when given. overrides: a nested dict merged over the file
    before validation (e.g. `{"world": {"size_m": 60}}`), for tests and sweeps.
    """
    p = _resolve_path(path)
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"scenario {p}: not valid TOML: {e}") from e
    data.setdefault("name", p.stem)
    return parse_scenario(data, seed=seed, overrides=overrides, source=str(p))


# --------------------------------------------------------------------------------------------
# Random generation (kind = "random")
# --------------------------------------------------------------------------------------------
def _count(rng: np.random.Generator, lim: tuple[int, int]) -> int:
    return int(rng.integers(lim[0], lim[1] + 1))


def generate_random_features(scn: Scenario) -> tuple[WorldConfig, list[Any]]:
    """Draw a world config and a feature list from the scenario's seed and `[random]` table."""
    rng = scn.rng("random-features")
    rc = scn.random
    half = scn.world.size_m / 2.0
    cx0, cy0 = scn.world.center_m
    start = np.array([scn.start.x_m, scn.start.y_m])
    world = scn.world.model_copy(
        update={
            "base_class": rc.base_classes[int(rng.integers(len(rc.base_classes)))],
            "relief_m": float(rng.uniform(0.1, 0.8)),
            "patch_fraction": float(rng.uniform(0.0, 0.2)),
        }
    )
    reserved: list[tuple[float, float, float]] = [(float(start[0]), float(start[1]), 4.0)]
    feats: list[Any] = []

    def free_spot(radius: float, margin: float = 2.0, tries: int = 60) -> tuple[float, float] | None:
        lim = half - radius - margin
        if lim <= 0:
            return None
        for _ in range(tries):
            x = cx0 + float(rng.uniform(-lim, lim))
            y = cy0 + float(rng.uniform(-lim, lim))
            if all(math.hypot(x - rx, y - ry) > radius + rr + margin for rx, ry, rr in reserved):
                reserved.append((x, y, radius))
                return x, y
        return None

    # terrain first: water, areas, ramps, rough, hills, pads (pads last so they stay clear)
    for _ in range(_count(rng, rc.water)):
        r = float(rng.uniform(6.0, min(25.0, half / 3)))
        c = free_spot(r)
        if c:
            if rng.random() < 0.5:
                feats.append(WaterFeature(type="water", center_m=c, radius_m=r))
            else:
                feats.append(
                    WaterFeature(type="water", center_m=c, size_m=(2 * r, float(rng.uniform(0.6, 1.4)) * r),
                                 yaw_deg=float(rng.uniform(0, 180)))
                )
    for _ in range(_count(rng, rc.areas)):
        r = float(rng.uniform(5.0, min(20.0, half / 3)))
        c = free_spot(r, margin=-r / 2)
        if c:
            cls = str(rng.choice(["hard_land", "sand", "grass", "paved", "hard_land"]))
            feats.append(
                AreaFeature(type="area", cls=cls, center_m=c, size_m=(2 * r, float(rng.uniform(0.5, 1.5)) * r),
                            yaw_deg=float(rng.uniform(0, 180)), flat=cls == "paved")
            )
    for _ in range(_count(rng, rc.hills)):
        r = float(rng.uniform(8.0, min(30.0, half / 2)))
        c = free_spot(r, margin=-r)
        if c:
            feats.append(HillFeature(type="hill", center_m=c, radius_m=r, height_m=float(rng.uniform(-1.0, 4.0))))
    for _ in range(_count(rng, rc.ramps)):
        length, width = float(rng.uniform(8, 16)), float(rng.uniform(4, 8))
        c = free_spot(length / 2)
        if c:
            feats.append(
                RampFeature(type="ramp", center_m=c, size_m=(length, width), yaw_deg=float(rng.uniform(0, 360)),
                            slope_deg=float(rng.uniform(12, 25)), cls=str(rng.choice(["paved", "grass", "hard_land"])))
            )
    for _ in range(_count(rng, rc.rough)):
        s = float(rng.uniform(5, 12))
        c = free_spot(s / 1.4)
        if c:
            feats.append(RoughFeature(type="rough", center_m=c, size_m=(s, s * float(rng.uniform(0.7, 1.3))),
                                      yaw_deg=float(rng.uniform(0, 90)), kerbs=int(rng.integers(0, 4))))
    for _ in range(_count(rng, rc.roads)):
        # a road crossing the world through a random point
        ang = float(rng.uniform(0, math.pi))
        px, py = cx0 + float(rng.uniform(-half / 2, half / 2)), cy0 + float(rng.uniform(-half / 2, half / 2))
        d = np.array([math.cos(ang), math.sin(ang)]) * half * 1.5
        bend = np.array([-d[1], d[0]]) / np.linalg.norm(d) * float(rng.uniform(-10, 10))
        pts = [(px - d[0], py - d[1]), (px + bend[0], py + bend[1]), (px + d[0], py + d[1])]
        feats.append(RoadFeature(type="road", points_m=pts, width_m=float(rng.uniform(4, 8))))
    for _ in range(_count(rng, rc.pads)):
        w, length = (float(rng.uniform(*rc.pad_size_m)) for _ in range(2))
        c = free_spot(math.hypot(w, length) / 2)
        if c:
            cls = str(rng.choice(["paved", "paved", "paved", "hard_land"]))
            feats.append(PadFeature(type="pad", cls=cls, center_m=c, size_m=(w, length), yaw_deg=float(rng.uniform(0, 90))))

    # objects: scattered over the whole world (the builder skips water/paved and the start area)
    whole = {"center_m": (cx0, cy0), "size_m": (2 * half - 2, 2 * half - 2)}
    for obj, lim, avoid in (
        ("tree", rc.trees, ["water", "paved"]),
        ("bush", rc.bushes, ["water", "paved"]),
        ("building", rc.buildings, ["water"]),
        ("car", rc.cars, ["water"]),
        ("person", rc.people, ["water"]),
        ("obstacle", rc.obstacles, ["water"]),
    ):
        n = _count(rng, lim)
        if n:
            feats.append(ScatterFeature(type="scatter", object=obj, count=n, avoid=avoid, **whole,
                                        min_spacing_m=6.0 if obj == "building" else 1.0))
    for _ in range(_count(rng, rc.forests)):
        r = float(rng.uniform(8, min(25.0, half / 3)))
        c = (cx0 + float(rng.uniform(-half + r, half - r)), cy0 + float(rng.uniform(-half + r, half - r)))
        feats.append(ScatterFeature(type="scatter", object=str(rng.choice(["tree", "conifer"])), center_m=c,
                                    radius_m=r, count=int(r * r * 0.06), min_spacing_m=2.5))
    for _ in range(_count(rng, rc.walkers)):
        pts = [(cx0 + float(rng.uniform(-half / 2, half / 2)), cy0 + float(rng.uniform(-half / 2, half / 2)))
               for _ in range(3)]
        feats.append(WalkerFeature(type="walker", path_m=pts, speed_mps=float(rng.uniform(0.8, 1.8))))
    return world, feats
