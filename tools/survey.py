"""`lars survey`: the landing-site search on a point-cloud file, written up as a report folder.

    lars survey CLOUD [--out DIR] [--config SEARCH.toml] [--class-map MAP.toml]
                      [--label-field NAME] [--no-labels] [--assume-class hard_land]
                      [--origin median|min] [--px-m 0.05]

Runs the same search as the mapping service (`services.mapping.sites.search_sites`, a
`SiteSearchConfig` from defaults or from `--config`, a TOML file whose top-level keys are
SiteSearchConfig fields, with an optional `[gear]` table) on a survey file, and writes:

- `report.json`: the input (file, format, counts, origin), where the classes came from, the
  resolved search config, the top sites with every term (position in file coordinates,
  class, score, sigma_z, slope, torque, yaw, raw points, edge distance, inlier ratio), the
  rejected counts per reason (and per class searched), and the no-site reason;
- `report.md`: the same for people;
- `score_map.png`: a top-down map (x right, y up): unobserved ground black, observed ground
  in its class colour darkened, each candidate site's cell coloured by log10(score)
  (viridis; rejected candidates dark red), the chosen sites circled (candidate radius) and
  numbered, a scale bar and the colour range in a strip below.

Readers: PLY and PCD through Open3D's tensor API (`o3d.t.io.read_point_cloud`, which keeps
extra per-point attributes such as a label field; the header is checked first, because
Open3D fills a truncated file with uninitialised memory and only warns), LAS and LAZ through
laspy (LAZ with the lazrs backend).

Classes per point, in this order:
1. `--no-labels`, or no label source in the file: every point is `--assume-class` (a landable
   class, default hard_land), and the report says so: the search is then purely geometric
   (water is only rejected because it returns few echoes).
2. `--class-map MAP.toml`: maps source values (LAS classification codes, or the values of the
   label field) to class names of shared_schema.classes, or to "unlabelled" (geometry only:
   counts as an obstacle, never as a site surface) or "drop" (the point is removed):

       [classes]          # the table name is optional: top-level keys work too
       2 = "hard_land"
       11 = "paved"
       default = "unlabelled"   # values not listed (default: unlabelled)

3. Without a class map: LAS/LAZ classification codes through `ASPRS_CLASS_MAP` (below); a
   label field's values are taken as our class indices (0 void .. 10 obstacle), as the
   mapping service writes them. A LAS file whose codes are all 0 or 1 (never classified /
   unclassified) counts as having no classes.

Coordinates: survey files are often in projected coordinates (UTM: 1e5 to 1e7 m) where
float32 arithmetic inside the search would lose centimetres. An origin (the per-axis median,
or minimum, of the cloud, rounded down to a whole metre) is subtracted before the search and
added back in the report; both frames appear in report.json.

Bad input (no such file, not a point cloud, truncated, empty, no finite points, a label field
that is not there, a class map naming unknown classes, a bad search config) stops with a
message and exit code 2 before anything is written. A readable cloud on which no site passes
gives a report with the no-site reason and exit code 0.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import logging
import math
import re
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services.mapping.sites import (
    PASSED,
    CandidateEvaluation,
    SiteSearchConfig,
    SiteSearchResult,
    evaluate_candidates,
    search_sites,
)
from shared_schema.classes import CLASS_INDEX, CLASS_NAMES, CLASSES, LANDING_PRIORITY, NUM_CLASSES

log = logging.getLogger("survey")

UNLABELLED = -1
DROP = -2
SPECIAL = {"unlabelled": UNLABELLED, "drop": DROP}

# ASPRS LAS 1.4 standard classification codes -> our classes. Codes not listed (8 and 12,
# reserved; 23-255, user-defined) count as unlabelled.
ASPRS_CLASS_MAP: dict[int, str] = {
    0: "unlabelled",  # created, never classified
    1: "unlabelled",  # unclassified
    2: "hard_land",  # ground
    3: "vegetation",  # low vegetation
    4: "vegetation",  # medium vegetation
    5: "vegetation",  # high vegetation
    6: "building",
    7: "drop",  # low point (noise)
    9: "water",
    10: "obstacle",  # rail
    11: "paved",  # road surface
    13: "obstacle",  # wire guard (shield)
    14: "obstacle",  # wire conductor (phase)
    15: "obstacle",  # transmission tower
    16: "obstacle",  # wire-structure connector (insulator)
    17: "obstacle",  # bridge deck: not a place to land
    18: "drop",  # high noise
    19: "obstacle",  # overhead structure
    20: "hard_land",  # ignored ground (breakline proximity)
    21: "unlabelled",  # snow: the surface under it is unknown
    22: "drop",  # temporal exclusion
}

# label-field names recognised without --label-field (compared case-insensitively)
LABEL_FIELDS = ("label", "labels", "class", "classification", "semantic", "semantic_label",
                "scalar_label", "scalar_class", "scalar_classification")

PLY_TYPES = {"char": 1, "int8": 1, "uchar": 1, "uint8": 1, "short": 2, "int16": 2, "ushort": 2, "uint16": 2,
             "int": 4, "int32": 4, "uint": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}


class SurveyInputError(ValueError):
    """A file, class map or config that cannot be used; the CLI exits with code 2."""


# ---------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------


@dataclass
class Cloud:
    """Points as read from a file, file coordinates."""

    path: str
    format: str  # "ply", "pcd", "las", "laz"
    points: np.ndarray  # (N,3) float64, metres, file frame
    codes: np.ndarray | None  # (N,) float64 per-point class source values, or None
    code_source: str | None  # e.g. "LAS classification", "field 'label'"
    fields: list[str] = field(default_factory=list)  # every per-point attribute in the file


def _header_lines(path: Path, end: tuple[str, ...], max_bytes: int = 65536) -> tuple[list[str], int]:
    """Text header lines up to and including the first line starting with one of `end`;
    returns (lines, byte length of the header)."""
    with open(path, "rb") as f:
        head = f.read(max_bytes)
    lines, pos = [], 0
    while pos < len(head):
        nl = head.find(b"\n", pos)
        if nl < 0:
            break
        try:
            line = head[pos:nl].decode("ascii").strip()
        except UnicodeDecodeError as e:
            raise SurveyInputError(f"{path}: the header is not text") from e
        lines.append(line)
        pos = nl + 1
        if line.split(" ", 1)[0] in end:
            return lines, pos
    raise SurveyInputError(f"{path}: no end of header found (not a {'PLY' if 'end_header' in end else 'PCD'} file?)")


def _count_data_lines(path: Path, start: int, limit: int) -> int:
    """Non-empty text lines after byte `start`, counting stops at `limit`."""
    n = 0
    with open(path, "rb") as f:
        f.seek(start)
        for line in f:
            if line.strip():
                n += 1
                if n >= limit:
                    break
    return n


def check_ply(path: Path) -> int:
    """Validate a PLY header against the file's size; returns the vertex count."""
    with open(path, "rb") as f:
        magic = f.read(4)
    if magic not in (b"ply\n", b"ply\r"):
        raise SurveyInputError(f"{path}: not a PLY file (no 'ply' magic line)")
    lines, hlen = _header_lines(path, ("end_header",))
    fmt = None
    elements: list[list[Any]] = []  # [name, count, fixed_bytes, has_list, props]
    for ln in lines[1:]:
        tok = ln.split()
        if not tok or tok[0] in ("comment", "obj_info", "end_header"):
            continue
        if tok[0] == "format" and len(tok) >= 2:
            fmt = tok[1]
        elif tok[0] == "element" and len(tok) == 3 and tok[2].isdigit():
            elements.append([tok[1], int(tok[2]), 0, False, []])
        elif tok[0] == "property" and elements:
            if len(tok) == 5 and tok[1] == "list" and tok[2] in PLY_TYPES:
                elements[-1][2] += PLY_TYPES[tok[2]]
                elements[-1][3] = True
                elements[-1][4].append(tok[4])
            elif len(tok) == 3 and tok[1] in PLY_TYPES:
                elements[-1][2] += PLY_TYPES[tok[1]]
                elements[-1][4].append(tok[2])
            else:
                raise SurveyInputError(f"{path}: bad PLY property line {ln!r}")
        else:
            raise SurveyInputError(f"{path}: bad PLY header line {ln!r}")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise SurveyInputError(f"{path}: unknown PLY format {fmt!r}")
    vertex = next((e for e in elements if e[0] == "vertex"), None)
    if vertex is None or not {"x", "y", "z"} <= set(vertex[4]):
        raise SurveyInputError(f"{path}: PLY has no vertex element with x, y, z")
    size = path.stat().st_size - hlen
    if fmt == "ascii":
        need = sum(e[1] for e in elements)
        got = _count_data_lines(path, hlen, need)
        if got < need:
            raise SurveyInputError(f"{path}: truncated PLY: the header declares {need} rows, the file has {got}")
    else:
        need = 0
        for e in elements:  # exact up to the first element with list properties, a lower bound after
            need += e[1] * e[2]
        if size < need:
            raise SurveyInputError(f"{path}: truncated PLY: the header declares at least {need} data bytes, "
                                   f"the file has {size}")
    return int(vertex[1])


def check_pcd(path: Path) -> int:
    """Validate a PCD header against the file's size; returns the point count."""
    lines, hlen = _header_lines(path, ("DATA",))
    head: dict[str, list[str]] = {}
    for ln in lines:
        if not ln or ln.startswith("#"):
            continue
        tok = ln.split()
        head[tok[0].upper()] = tok[1:]
    fields = head.get("FIELDS", [])
    if not {"x", "y", "z"} <= set(fields):
        raise SurveyInputError(f"{path}: not a PCD file with x, y, z fields (FIELDS {fields})")
    try:
        sizes = [int(s) for s in head.get("SIZE", [])]
        counts = [int(c) for c in head.get("COUNT", ["1"] * len(fields))]
        if "POINTS" in head:
            n = int(head["POINTS"][0])
        else:
            n = int(head["WIDTH"][0]) * int(head["HEIGHT"][0])
    except (ValueError, KeyError, IndexError) as e:
        raise SurveyInputError(f"{path}: bad PCD header ({e})") from e
    if len(sizes) != len(fields) or len(counts) != len(fields):
        raise SurveyInputError(f"{path}: PCD header SIZE/COUNT do not match FIELDS")
    kind = head["DATA"][0].lower() if head.get("DATA") else ""
    row = sum(s * c for s, c in zip(sizes, counts, strict=True))
    size = path.stat().st_size - hlen
    if kind == "ascii":
        got = _count_data_lines(path, hlen, n)
        if got < n:
            raise SurveyInputError(f"{path}: truncated PCD: the header declares {n} points, the file has {got} rows")
    elif kind == "binary":
        if size < n * row:
            raise SurveyInputError(f"{path}: truncated PCD: {n} points need {n * row} bytes, the file has {size}")
    elif kind == "binary_compressed":
        with open(path, "rb") as f:
            f.seek(hlen)
            sz = np.frombuffer(f.read(8), dtype="<u4")
        if sz.size != 2 or int(sz[1]) != n * row or size < 8 + int(sz[0]):
            raise SurveyInputError(f"{path}: truncated or corrupt compressed PCD")
    else:
        raise SurveyInputError(f"{path}: unknown PCD DATA kind {kind!r}")
    return n


def _pick_label_field(names: list[str], wanted: str | None, path: Path) -> str | None:
    if wanted is not None:
        for n in names:
            if n == wanted or n.lower() == wanted.lower():
                return n
        raise SurveyInputError(f"{path}: no per-point field {wanted!r}; the file has {', '.join(names) or 'none'}")
    by_lower = {n.lower(): n for n in names}
    return next((by_lower[c] for c in LABEL_FIELDS if c in by_lower), None)


def read_open3d(path: Path, fmt: str, label_field: str | None) -> Cloud:
    """PLY or PCD through o3d.t.io (keeps extra attributes); header checked first."""
    n_decl = check_ply(path) if fmt == "ply" else check_pcd(path)
    try:
        import open3d as o3d
    except ModuleNotFoundError as e:
        raise SurveyInputError("reading PLY/PCD needs open3d: pip install '.[compute]'") from e
    if n_decl == 0:
        raise SurveyInputError(f"{path}: the file holds no points")
    pc = o3d.t.io.read_point_cloud(str(path))
    names = [k for k in pc.point if k != "positions"]
    if "positions" not in pc.point or pc.is_empty():
        raise SurveyInputError(f"{path}: Open3D read no points from it")
    pts = pc.point.positions.numpy().astype(np.float64).reshape(-1, 3)
    if pts.shape[0] != n_decl:
        raise SurveyInputError(f"{path}: the header declares {n_decl} points, Open3D read {pts.shape[0]}")
    extra = [k for k in names if k not in ("colors", "normals")]
    lf = _pick_label_field(extra, label_field, path)
    codes = None
    if lf is not None:
        arr = pc.point[lf].numpy()
        if arr.ndim == 2 and arr.shape[1] != 1:
            raise SurveyInputError(f"{path}: field {lf!r} has {arr.shape[1]} values per point; a label needs 1")
        codes = arr.reshape(-1).astype(np.float64)
    return Cloud(str(path), fmt, pts, codes, None if lf is None else f"field '{lf}'", names)


def read_laspy(path: Path, fmt: str) -> Cloud:
    """LAS or LAZ through laspy (LAZ decoded by lazrs)."""
    try:
        import laspy
    except ModuleNotFoundError as e:
        raise SurveyInputError("reading LAS/LAZ needs laspy and lazrs: pip install laspy lazrs") from e
    with open(path, "rb") as f:
        if f.read(4) != b"LASF":
            raise SurveyInputError(f"{path}: not a LAS/LAZ file (no 'LASF' signature)")
    try:
        # laspy logs its own traceback for a truncated LAZ before raising; we report the error ourselves
        las_log = logging.getLogger("laspy")
        level, las_log.level = las_log.level, logging.CRITICAL + 1
        try:
            las = laspy.read(str(path))
        finally:
            las_log.setLevel(level)
        pts = np.stack([np.asarray(las.x, dtype=np.float64), np.asarray(las.y, dtype=np.float64),
                        np.asarray(las.z, dtype=np.float64)], axis=1)
        codes = np.asarray(las.classification).astype(np.float64)
        names = list(las.point_format.dimension_names)
    except Exception as e:  # laspy/lazrs raise ValueError, LaspyException, LazrsError, ...
        hint = " (LAZ needs the lazrs backend: pip install lazrs)" if "backend" in str(e).lower() else ""
        raise SurveyInputError(f"{path}: cannot read it as {fmt.upper()}: {e}{hint}") from e
    if pts.shape[0] == 0:
        raise SurveyInputError(f"{path}: the file holds no points")
    source = "LAS classification"
    if codes.size and np.all((codes == 0) | (codes == 1)):
        codes, source = None, None  # never classified / unclassified only
    return Cloud(str(path), fmt, pts, codes, source, names)


def read_cloud(path: str | Path, label_field: str | None = None) -> Cloud:
    """Read a PLY, PCD, LAS or LAZ file. Raises SurveyInputError with the reason."""
    p = Path(path)
    if not p.is_file():
        raise SurveyInputError(f"{p}: no such file")
    if p.stat().st_size == 0:
        raise SurveyInputError(f"{p}: the file is empty")
    fmt = p.suffix.lower().lstrip(".")
    if fmt in ("ply", "pcd"):
        return read_open3d(p, fmt, label_field)
    if fmt in ("las", "laz"):
        if label_field is not None and label_field.lower() != "classification":
            raise SurveyInputError(f"{p}: --label-field for LAS/LAZ can only be 'classification'")
        return read_laspy(p, fmt)
    raise SurveyInputError(f"{p}: unknown point-cloud format {p.suffix!r}; use .ply, .pcd, .las or .laz")


# ---------------------------------------------------------------------------------------
# Classes
# ---------------------------------------------------------------------------------------


def _class_value(name: Any, key: str, source: str) -> int:
    if not isinstance(name, str):
        raise SurveyInputError(f"{source}: value of {key!r} must be a class name string, got {name!r}")
    if name in SPECIAL:
        return SPECIAL[name]
    if name not in CLASS_INDEX:
        raise SurveyInputError(f"{source}: unknown class {name!r} for {key!r}; use one of "
                               f"{', '.join(CLASS_NAMES)}, unlabelled, drop")
    return CLASS_INDEX[name]


def parse_class_map(values: dict[str, Any], source: str = "<class map>") -> tuple[dict[int, int], int]:
    """{"2": "hard_land", ..., "default": "unlabelled"} -> ({2: HARD_LAND, ...}, default index).

    Keys are integer source values (as TOML strings); values class names, "unlabelled" or "drop".
    """
    table = values.get("classes", values)
    if not isinstance(table, dict):
        raise SurveyInputError(f"{source}: [classes] must be a table of value = \"class name\"")
    extra = sorted(set(values) - {"classes"}) if "classes" in values else []
    if extra:
        raise SurveyInputError(f"{source}: unknown keys next to [classes]: {', '.join(extra)}")
    out: dict[int, int] = {}
    default = UNLABELLED
    for key, name in table.items():
        if key == "default":
            default = _class_value(name, key, source)
            continue
        if not re.fullmatch(r"[+-]?\d+", str(key).strip()):
            raise SurveyInputError(f"{source}: key {key!r} is not an integer source value")
        out[int(key)] = _class_value(name, key, source)
    return out, default


def load_class_map(path: str | Path) -> tuple[dict[int, int], int]:
    p = Path(path)
    try:
        values = tomllib.loads(p.read_text())
    except FileNotFoundError as e:
        raise SurveyInputError(f"{p}: no such class-map file") from e
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise SurveyInputError(f"{p}: not a valid TOML class map: {e}") from e
    return parse_class_map(values, str(p))


ASPRS_DEFAULT, _ = parse_class_map({str(k): v for k, v in ASPRS_CLASS_MAP.items()}, "ASPRS_CLASS_MAP")


def apply_class_map(codes: np.ndarray, cmap: dict[int, int], default: int) -> np.ndarray:
    """(N,) float source values -> (N,) int64 class index, UNLABELLED or DROP.

    Non-finite or non-integer values take `default`."""
    out = np.full(codes.shape[0], default, dtype=np.int64)
    ok = np.isfinite(codes) & (codes == np.round(codes))
    vals = np.where(ok, codes, 0).astype(np.int64)
    for k, v in cmap.items():
        out[ok & (vals == k)] = v
    return out


def identity_labels(codes: np.ndarray) -> np.ndarray:
    """A label field that already holds our class indices: values outside 0..10 -> UNLABELLED."""
    ok = np.isfinite(codes) & (codes == np.round(codes)) & (codes >= 0) & (codes < NUM_CLASSES)
    return np.where(ok, np.nan_to_num(codes), UNLABELLED).astype(np.int64)


# ---------------------------------------------------------------------------------------
# The survey core: arrays in, results out
# ---------------------------------------------------------------------------------------


@dataclass
class Survey:
    """Search results for one cloud; positions in the local frame (file frame - origin)."""

    origin_m: np.ndarray  # (3,) float64 file-frame coordinates of the local origin
    points_local: np.ndarray  # (N,3) float64 finite points, local frame
    labels: np.ndarray  # (N,) int64 class index or -1
    result: SiteSearchResult
    evaluations: dict[int, CandidateEvaluation]  # per searched class, for the score map
    n_dropped_nonfinite: int


def choose_origin(points: np.ndarray, mode: str) -> np.ndarray:
    """(N,3) finite file-frame points -> (3,) origin, rounded down to whole metres."""
    if mode == "median":
        o = np.median(points, axis=0)
    elif mode == "min":
        o = points.min(axis=0)
    else:
        raise SurveyInputError(f"unknown origin mode {mode!r}; use median or min")
    return np.floor(o)


def survey(points_file: np.ndarray, labels: np.ndarray, cfg: SiteSearchConfig, origin: str = "median") -> Survey:
    """Search a cloud in a local frame.

    points_file: (N,3) float64, metres, file frame (non-finite rows are dropped and counted).
    labels: (N,) int64 class index per point, -1 unlabelled.
    """
    finite = np.isfinite(points_file).all(axis=1)
    pts, lab = points_file[finite], labels[finite]
    if pts.shape[0] == 0:
        raise SurveyInputError("no finite points in the cloud")
    o = choose_origin(pts, origin)
    local = pts - o
    res = search_sites(local, lab, None, cfg)
    # The score map: the same evaluation per searched class. (For a second class the
    # RANSAC draws differ from the search's, which shares one generator over the classes.)
    evals = {c: evaluate_candidates(local, lab, c, None, cfg) for c in res.classes_searched}
    return Survey(o, local, lab, res, evals, int((~finite).sum()))


# ---------------------------------------------------------------------------------------
# The score map
# ---------------------------------------------------------------------------------------

LEGEND_PX = 44
UNOBSERVED_BGR = (12, 12, 12)
REJECTED_BGR = (30, 30, 110)
UNLABELLED_BGR = (70, 70, 70)


@dataclass
class MapFrame:
    """Pixel grid of the score map: pixel (row, col) centre at
    (x_min + (col + 0.5) * m_per_px, y_max - (row + 0.5) * m_per_px), local frame."""

    x_min: float
    y_max: float
    m_per_px: float
    width: int
    map_height: int

    @property
    def height(self) -> int:
        return self.map_height + LEGEND_PX

    def to_px(self, xy: np.ndarray) -> np.ndarray:
        return np.stack([(xy[:, 0] - self.x_min) / self.m_per_px, (self.y_max - xy[:, 1]) / self.m_per_px], axis=1)


def map_frame(points_local: np.ndarray, m_per_px: float | None, pad_m: float, max_side_px: int = 800) -> MapFrame:
    """The pixel grid over the cloud's xy extent plus pad_m; m_per_px None: longest side ~max_side_px."""
    lo = points_local[:, :2].min(axis=0) - pad_m
    hi = points_local[:, :2].max(axis=0) + pad_m
    span = np.maximum(hi - lo, 1e-3)
    if m_per_px is None:
        m_per_px = float(max(span.max() / max_side_px, 0.01))
    w = int(math.ceil(span[0] / m_per_px))
    h = int(math.ceil(span[1] / m_per_px))
    if w * h > 25_000_000:
        raise SurveyInputError(f"--px-m {m_per_px} gives a {w} x {h} px map; choose a larger value")
    return MapFrame(float(lo[0]), float(hi[1]), float(m_per_px), w, h)


def _viridis(t: np.ndarray) -> np.ndarray:
    """(N,) in [0,1] -> (N,3) uint8 BGR, OpenCV's viridis."""
    import cv2

    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8).reshape(-1, 1), cv2.COLORMAP_VIRIDIS).reshape(256, 3)
    return lut[np.clip(np.round(t * 255), 0, 255).astype(np.int64)]


def render_score_map(sv: Survey, cfg: SiteSearchConfig, frame: MapFrame) -> tuple[np.ndarray, dict[str, Any]]:
    """(H,W,3) uint8 BGR image of the score map and its legend values."""
    import cv2

    W, Hm = frame.width, frame.map_height
    img = np.zeros((frame.height, W, 3), dtype=np.uint8)
    img[:Hm] = UNOBSERVED_BGR
    # Observed ground on a cell grid of candidate_spacing_m: the dominant class, darkened.
    cell = max(cfg.candidate_spacing_m, frame.m_per_px)
    xs = frame.x_min + (np.arange(W) + 0.5) * frame.m_per_px
    ys = frame.y_max - (np.arange(Hm) + 0.5) * frame.m_per_px
    ncx = int(math.ceil(W * frame.m_per_px / cell)) + 1
    ncy = int(math.ceil(Hm * frame.m_per_px / cell)) + 1
    pcx = np.clip(((xs - frame.x_min) / cell).astype(np.int64), 0, ncx - 1)
    pcy = np.clip(((frame.y_max - ys) / cell).astype(np.int64), 0, ncy - 1)

    def cells_of(xy: np.ndarray) -> np.ndarray:
        ci = np.clip(((xy[:, 0] - frame.x_min) / cell).astype(np.int64), 0, ncx - 1)
        cj = np.clip(((frame.y_max - xy[:, 1]) / cell).astype(np.int64), 0, ncy - 1)
        return cj * ncx + ci

    pc = cells_of(sv.points_local[:, :2])
    lab = sv.labels + 1  # 0 = unlabelled
    votes = np.bincount(pc * (NUM_CLASSES + 1) + lab, minlength=ncx * ncy * (NUM_CLASSES + 1)).reshape(-1, NUM_CLASSES + 1)
    observed = votes.sum(axis=1) > 0
    dom = votes.argmax(axis=1)
    palette = np.array([UNLABELLED_BGR] + [tuple(int(0.45 * v) for v in c.rgb[::-1]) for c in CLASSES], dtype=np.uint8)
    cell_bgr = np.where(observed[:, None], palette[dom], np.array(UNOBSERVED_BGR, dtype=np.uint8))
    # Candidates: best score per cell (rejected = 0).
    score = np.full(ncx * ncy, np.nan)
    for ev in sv.evaluations.values():
        if ev.reason.size == 0:
            continue
        c = cells_of(ev.centre_xyz[:, :2])
        s = np.where(ev.reason == PASSED, ev.score, 0.0)
        np.fmax.at(score, c, s)
    passed = score > 0
    legend: dict[str, Any] = {"log10_score_min": None, "log10_score_max": None}
    if passed.any():
        ls = np.log10(score[passed])
        lo, hi = float(ls.min()), float(ls.max())
        legend = {"log10_score_min": lo, "log10_score_max": hi}
        cell_bgr[passed] = _viridis((ls - lo) / (hi - lo) if hi > lo else np.ones_like(ls))
    cell_bgr[(score == 0)] = REJECTED_BGR
    img[:Hm] = cell_bgr.reshape(ncy, ncx, 3)[pcy][:, pcx]
    # Chosen sites: a circle of the candidate radius, numbered.
    r_px = max(3, int(round(cfg.candidate_radius_m / frame.m_per_px)))
    for k, s in enumerate(sv.result.sites, start=1):
        u, v = frame.to_px(np.array([s.position_m[:2]]))[0]
        centre = (int(round(u)), int(round(v)))
        cv2.circle(img, centre, r_px, (0, 0, 0), 4 if k == 1 else 3, cv2.LINE_AA)
        cv2.circle(img, centre, r_px, (255, 255, 255), 2 if k == 1 else 1, cv2.LINE_AA)
        (tw, th), _ = cv2.getTextSize(str(k), cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
        org = (centre[0] - tw // 2, centre[1] + th // 2)
        cv2.putText(img, str(k), org, cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(img, str(k), org, cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    # Legend strip: scale bar, colour range.
    img[Hm:] = (32, 32, 32)
    width_m = W * frame.m_per_px
    target = width_m / 4
    bar_m = max((b * 10.0**e for e in range(-2, 6) for b in (1, 2, 5) if b * 10.0**e <= target), default=target)
    bar_px = max(1, int(round(bar_m / frame.m_per_px)))
    y0 = Hm + 14
    cv2.rectangle(img, (8, y0), (8 + bar_px, y0 + 6), (255, 255, 255), -1)
    cv2.putText(img, f"{bar_m:g} m", (8, y0 + 24), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    x1 = 16 + bar_px + 40
    gw = min(160, W - x1 - 8)
    if gw > 20:
        grad = _viridis(np.linspace(0, 1, gw))
        img[y0:y0 + 8, x1:x1 + gw] = grad[None, :, :]
        if legend["log10_score_min"] is not None:
            txt = f"log10 score {legend['log10_score_min']:.1f} .. {legend['log10_score_max']:.1f}"
        else:
            txt = "no candidate passed"
        cv2.putText(img, txt, (x1, y0 + 24), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    legend["scale_bar_m"] = bar_m
    return img, legend


# ---------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------


def _f(v: float, nd: int = 4) -> float | None:
    return None if v is None or not math.isfinite(v) else round(float(v), nd)


def site_dict(rank: int, s: Any, origin: np.ndarray) -> dict[str, Any]:
    local = np.asarray(s.position_m, dtype=np.float64)
    return {
        "rank": rank,
        "position_m": [round(float(v), 3) for v in local + origin],
        "position_local_m": [round(float(v), 3) for v in local],
        "class": s.class_name,
        "score": _f(s.score, 2),
        "sigma_z_m": _f(s.sigma_z_m, 4),
        "slope_deg": _f(math.degrees(s.alpha_rad), 2),
        "torque_nm": _f(s.torque_nm, 4),
        "yaw_deg": _f(math.degrees(s.yaw_rad), 1),
        "n_points": int(s.n_points),
        "edge_distance_m": _f(s.edge_distance_m, 3),
        "inlier_ratio": _f(s.inlier_ratio, 3),
    }


def point_density(points_local: np.ndarray) -> float:
    """Median points per m^2 over the occupied 1 m cells."""
    ij = np.floor(points_local[:, :2] - points_local[:, :2].min(axis=0)).astype(np.int64)
    _, cnt = np.unique(ij[:, 0] * (ij[:, 1].max() + 1) + ij[:, 1], return_counts=True)
    return float(np.median(cnt)) if cnt.size else 0.0


def build_report(cloud: Cloud, sv: Survey, cfg: SiteSearchConfig, classes: dict[str, Any], notes: list[str],
                 png: dict[str, Any]) -> dict[str, Any]:
    res = sv.result
    counts = np.bincount(sv.labels + 1, minlength=NUM_CLASSES + 1)
    lo = sv.points_local.min(axis=0)
    hi = sv.points_local.max(axis=0)
    return {
        "input": {
            "path": cloud.path,
            "format": cloud.format,
            "fields": cloud.fields,
            "n_points_read": int(cloud.points.shape[0]),
            "n_points_used": int(sv.points_local.shape[0]),
            "n_dropped_nonfinite": sv.n_dropped_nonfinite,
            "n_dropped_by_class_map": classes.get("n_dropped", 0),
            "origin_m": [float(v) for v in sv.origin_m],
            "extent_min_m": [round(float(v), 3) for v in lo + sv.origin_m],
            "extent_max_m": [round(float(v), 3) for v in hi + sv.origin_m],
            "median_density_per_m2": round(point_density(sv.points_local), 1),
        },
        "classes": {**{k: v for k, v in classes.items() if k != "n_dropped"},
                    "points_per_class": {("unlabelled" if i == 0 else CLASS_NAMES[i - 1]): int(c)
                                         for i, c in enumerate(counts) if c}},
        "config": dataclasses.asdict(cfg),
        "result": {
            "n_sites": len(res.sites),
            "no_site": res.no_site,
            "class": None if res.class_index is None else CLASS_NAMES[res.class_index],
            "classes_searched": [CLASS_NAMES[c] for c in res.classes_searched],
            "n_candidates": res.n_candidates,
            "rejected": dict(res.rejected),
            "rejected_per_class": {CLASS_NAMES[c]: v for c, v in res.rejected_per_class.items()},
        },
        "sites": [site_dict(k, s, sv.origin_m) for k, s in enumerate(res.sites, start=1)],
        "notes": notes,
        "score_map": png,
    }


def _m(v: float | None, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def report_markdown(rep: dict[str, Any]) -> str:
    inp, res = rep["input"], rep["result"]
    o = inp["origin_m"]
    lines = [
        f"# Landing-site survey: {Path(inp['path']).name}",
        "",
        f"- file: `{inp['path']}` ({inp['format'].upper()}), {inp['n_points_read']} points read, "
        f"{inp['n_points_used']} used ({inp['n_dropped_nonfinite']} non-finite dropped, "
        f"{inp['n_dropped_by_class_map']} dropped by the class map)",
        f"- extent: x {inp['extent_min_m'][0]:.2f} .. {inp['extent_max_m'][0]:.2f}, "
        f"y {inp['extent_min_m'][1]:.2f} .. {inp['extent_max_m'][1]:.2f}, "
        f"z {inp['extent_min_m'][2]:.2f} .. {inp['extent_max_m'][2]:.2f} m; median density "
        f"{inp['median_density_per_m2']} points/m^2",
        f"- local origin subtracted for the search: ({o[0]:.0f}, {o[1]:.0f}, {o[2]:.0f}) m; positions below "
        "are in the file's coordinates",
        f"- classes: {rep['classes']['source']}",
        "",
    ]
    if rep["notes"]:
        lines += ["**Notes**", ""] + [f"- {n}" for n in rep["notes"]] + [""]
    if rep["sites"]:
        lines += [f"## {len(rep['sites'])} site(s), class {res['class']}", "",
                  "| # | x m | y m | z m | class | score | sigma_z m | slope deg | torque N m | yaw deg | points "
                  "| edge m |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for s in rep["sites"]:
            p = s["position_m"]
            lines.append(f"| {s['rank']} | {p[0]:.2f} | {p[1]:.2f} | {p[2]:.2f} | {s['class']} | {_m(s['score'], '.4g')} | "
                         f"{_m(s['sigma_z_m'], '.4f')} | {_m(s['slope_deg'], '.2f')} | {_m(s['torque_nm'], '.3f')} | "
                         f"{_m(s['yaw_deg'], '.0f')} | {s['n_points']} | {_m(s['edge_distance_m'], '.2f')} |")
    else:
        lines += ["## No site", "", f"Reason: **{res['no_site']}**."]
    lines += ["", f"## Candidates: {res['n_candidates']} over classes {', '.join(res['classes_searched']) or 'none'}",
              "", "| rejected because | count |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in res["rejected"].items()]
    lines += ["", "![score map](score_map.png)", "",
              f"Score map: {rep['score_map']['width_px']} x {rep['score_map']['height_px']} px, "
              f"{rep['score_map']['m_per_px']:.3f} m per pixel, north (+y) up; black: unobserved; dark class "
              "colours: observed ground; dark red: rejected candidates; viridis: log10 score of passing "
              "candidates; circles: the chosen sites, numbered by rank.", ""]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------


def load_search_config(path: str | None) -> SiteSearchConfig:
    if path is None:
        return SiteSearchConfig()
    p = Path(path)
    try:
        values = tomllib.loads(p.read_text())
    except FileNotFoundError as e:
        raise SurveyInputError(f"{p}: no such config file") from e
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise SurveyInputError(f"{p}: not valid TOML: {e}") from e
    try:
        return SiteSearchConfig.from_dict(values)
    except (TypeError, ValueError) as e:
        raise SurveyInputError(f"{p}: {e}") from e


def resolve_labels(cloud: Cloud, args: argparse.Namespace, notes: list[str]) -> tuple[np.ndarray, dict[str, Any]]:
    """Per-point labels (N,) int64 (class index, -1 unlabelled, -2 drop) and a description."""
    assume = args.assume_class
    if assume not in CLASS_INDEX or CLASS_INDEX[assume] not in LANDING_PRIORITY:
        raise SurveyInputError(f"--assume-class {assume!r} must be a landable class: "
                               f"{', '.join(CLASS_NAMES[c] for c in LANDING_PRIORITY)}")
    n = cloud.points.shape[0]
    if args.class_map is not None and (cloud.codes is None or args.no_labels):
        raise SurveyInputError(f"--class-map given, but {'--no-labels is set' if args.no_labels else 'the file has no class field'}"
                               f" (fields: {', '.join(cloud.fields) or 'none'})")
    if cloud.codes is None or args.no_labels:
        why = "--no-labels" if args.no_labels else "the file carries no per-point classes"
        notes.append(f"No classes used ({why}): every point is treated as '{assume}'. The search is purely "
                     "geometric: it cannot tell water, roofs or vegetation from ground except by their shape "
                     "and point density.")
        return np.full(n, CLASS_INDEX[assume], dtype=np.int64), {"source": f"assumed: all points '{assume}' ({why})"}
    if args.class_map is not None:
        cmap, default = load_class_map(args.class_map)
        mapper = functools.partial(apply_class_map, cmap=cmap, default=default)
        desc = f"{cloud.code_source} through the class map {args.class_map}"
        table = {str(k): _name(v) for k, v in sorted(cmap.items())} | {"default": _name(default)}
    elif cloud.format in ("las", "laz"):
        mapper = functools.partial(apply_class_map, cmap=ASPRS_DEFAULT, default=UNLABELLED)
        desc = f"{cloud.code_source} through the default ASPRS map"
        table = {str(k): v for k, v in ASPRS_CLASS_MAP.items()} | {"default": "unlabelled"}
    else:
        mapper = identity_labels
        desc = f"{cloud.code_source}, values taken as shared_schema class indices"
        table = {str(i): n_ for i, n_ in enumerate(CLASS_NAMES)} | {"default": "unlabelled"}
    labels = mapper(cloud.codes)
    vals, cnt = np.unique(cloud.codes[np.isfinite(cloud.codes)], return_counts=True)
    unmapped = [(v, c) for v, c, lab in zip(vals, cnt, mapper(vals), strict=True) if lab == UNLABELLED]
    if unmapped:
        shown = ", ".join(f"{v:g} ({c})" for v, c in unmapped[:8])
        notes.append(f"Source values counted as unlabelled (value (points)): {shown}"
                     + (" ..." if len(unmapped) > 8 else ""))
    if not (labels >= 0).any():
        notes.append("No point carries a class after the class map; nothing can be searched.")
    return labels, {"source": desc, "class_map": table}


def _name(v: int) -> str:
    return {UNLABELLED: "unlabelled", DROP: "drop"}.get(v, CLASS_NAMES[v] if v >= 0 else str(v))


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="lars survey", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("cloud", help="point-cloud file: .ply, .pcd, .las or .laz")
    ap.add_argument("--out", default=None, help="report folder (default: <cloud name>_survey next to the file)")
    ap.add_argument("--config", default=None, help="TOML file of SiteSearchConfig fields")
    ap.add_argument("--class-map", default=None, help="TOML: source value -> class name (see the module docs)")
    ap.add_argument("--label-field", default=None, help="per-point field holding classes (PLY/PCD)")
    ap.add_argument("--no-labels", action="store_true", help="ignore any classes in the file")
    ap.add_argument("--assume-class", default="hard_land", help="class of every point without classes")
    ap.add_argument("--origin", choices=("median", "min"), default="median", help="local origin for the search")
    ap.add_argument("--px-m", type=float, default=None, help="score map metres per pixel (default: ~800 px side)")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        if args.px_m is not None and not (args.px_m > 0 and math.isfinite(args.px_m)):
            raise SurveyInputError(f"--px-m must be > 0, got {args.px_m}")
        cfg = load_search_config(args.config)
        cloud = read_cloud(args.cloud, args.label_field)
        notes: list[str] = []
        labels, classes = resolve_labels(cloud, args, notes)
        keep = labels != DROP
        classes["n_dropped"] = int((~keep).sum())
        pts = cloud.points[keep]
        if pts.shape[0] == 0:
            raise SurveyInputError(f"{cloud.path}: the class map drops every point")
        if not np.isfinite(pts).all(axis=1).any():
            raise SurveyInputError(f"{cloud.path}: no finite points (every row has a NaN or inf coordinate)")
        sv = survey(pts, labels[keep], cfg, args.origin)
        frame = map_frame(sv.points_local, args.px_m, cfg.candidate_radius_m)
    except SurveyInputError as e:
        sys.stderr.write(f"lars survey: error: {e}\n")
        return 2
    res = sv.result
    if res.no_site is not None and res.rejected.get("too_few_points", 0) >= max(1, res.n_candidates // 2):
        dens = point_density(sv.points_local)
        notes.append(f"Most candidates have too few points: the cloud's median density is {dens:.1f} points/m^2, "
                     f"the search wants {cfg.min_density_per_m2:g} in each candidate disc "
                     "(min_density_per_m2 in --config).")
    if sv.n_dropped_nonfinite:
        notes.append(f"{sv.n_dropped_nonfinite} points with non-finite coordinates were dropped.")
    img, legend = render_score_map(sv, cfg, frame)
    png = {"file": "score_map.png", "width_px": frame.width, "height_px": frame.height, "map_height_px": frame.map_height,
           "m_per_px": frame.m_per_px, "x_min_m": frame.x_min + float(sv.origin_m[0]),
           "y_max_m": frame.y_max + float(sv.origin_m[1]), **legend}
    rep = build_report(cloud, sv, cfg, classes, notes, png)
    out = Path(args.out) if args.out else Path(args.cloud).with_name(Path(args.cloud).stem + "_survey")
    try:
        out.mkdir(parents=True, exist_ok=True)
        import cv2

        if not cv2.imwrite(str(out / "score_map.png"), img):
            raise OSError(f"cannot write {out / 'score_map.png'}")
        (out / "report.json").write_text(json.dumps(rep, indent=1) + "\n")
        (out / "report.md").write_text(report_markdown(rep))
    except OSError as e:
        sys.stderr.write(f"lars survey: error: cannot write the report: {e}\n")
        return 2
    if res.sites:
        b = rep["sites"][0]
        log.info("best site at (%.2f, %.2f, %.2f), class %s, score %.4g; report in %s", *b["position_m"], b["class"],
                 b["score"], out)
    else:
        log.info("no site (%s); report in %s", res.no_site, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
