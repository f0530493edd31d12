"""Candidates from a synthetic label image with known regions."""

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from services.vision.candidates import CandidateInputError, extract_candidates, ground_pixel_area_m2  # noqa: E402
from shared_schema.classes import BUILDING, GRASS, PAVED, SAND, VOID, WATER  # noqa: E402

FX, FY, CX, CY = 500.0, 400.0, 320.0, 240.0
K = np.array([[FX, 0, CX], [0, FY, CY], [0, 0, 1]], float)


def _scene():
    labels = np.full((480, 640), VOID, np.uint8)
    labels[50:150, 100:300] = PAVED  # 100 x 200 rectangle: area 20000, centroid (199.5, 99.5)
    labels[300:400, 400:600] = GRASS  # 100 x 200
    cv2.circle(labels, (150, 350), 60, SAND, -1)  # disc
    labels[200:260, 500:560] = WATER  # not landable
    labels[10:14, 10:14] = PAVED  # 16 px speck: below min_area
    labels[420:470, 20:70] = BUILDING
    return labels


def test_regions_areas_centroids_and_ground_area():
    labels = _scene()
    alt = 40.0
    cands = extract_candidates(labels, K, alt, min_area_px=100)
    by_class = {c.class_name: c for c in cands}
    assert set(by_class) == {"paved", "grass", "sand"}, f"classes {sorted(by_class)}"
    paved = by_class["paved"]
    assert paved.area_px == 20000, f"paved area {paved.area_px} px"
    assert paved.centroid_px == pytest.approx((199.5, 99.5), abs=0.01)
    assert paved.bbox_xywh == (100, 50, 200, 100)
    px_m2 = (alt / FX) * (alt / FY)
    assert paved.area_m2 == pytest.approx(20000 * px_m2, rel=0.01), f"paved {paved.area_m2} m^2"
    # 200 px x 100 px at 40 m: (200*40/500) m x (100*40/400) m = 16 m x 10 m
    assert paved.area_m2 == pytest.approx(160.0, rel=0.01)
    assert paved.centroid_offset_m == pytest.approx(
        ((199.5 - CX) * alt / FX, (99.5 - CY) * alt / FY), rel=1e-6
    )
    (rcx, rcy), (rw, rh), _ = paved.rotated_rect
    assert (rcx, rcy) == pytest.approx((199.5, 99.5), abs=0.6)
    assert sorted((rw, rh)) == pytest.approx([99, 199], abs=1.01)
    assert paved.compactness == pytest.approx(1.0, abs=0.02), f"rectangle compactness {paved.compactness}"
    sand = by_class["sand"]
    disc_area = np.pi * 60**2
    assert sand.area_px == pytest.approx(disc_area, rel=0.02)
    assert sand.centroid_px == pytest.approx((150, 350), abs=0.5)
    assert sand.compactness == pytest.approx(np.pi / 4, abs=0.05), f"disc compactness {sand.compactness}"
    assert ground_pixel_area_m2(K, alt) == pytest.approx(px_m2)


def test_ranking_ids_and_determinism():
    labels = _scene()
    cands = extract_candidates(labels, K, 40.0, min_area_px=100)
    assert [c.id for c in cands] == list(range(len(cands)))
    scores = [c.score for c in cands]
    assert scores == sorted(scores, reverse=True), f"not sorted by score: {scores}"
    # paved and grass have the same shape and size: class priority decides
    names = [c.class_name for c in cands]
    assert names.index("paved") < names.index("grass"), f"order {names}"
    again = extract_candidates(labels.copy(), K, 40.0, min_area_px=100)
    assert [c.to_dict() for c in again] == [c.to_dict() for c in cands], "not deterministic"


def test_without_intrinsics_no_metres_and_min_area():
    labels = _scene()
    cands = extract_candidates(labels, None, None, min_area_px=10, open_kernel_px=0)
    assert all(c.area_m2 is None and c.centroid_offset_m is None for c in cands)
    assert any(c.area_px == 16 for c in cands), "the 4x4 speck should pass min_area_px=10 without opening"
    cands = extract_candidates(labels, None, None, min_area_px=10, open_kernel_px=5)
    assert not any(c.area_px == 16 for c in cands), "a 5x5 opening should remove the 4x4 speck"
    assert len(extract_candidates(labels, K, 40.0, min_area_px=100, max_candidates=1)) == 1
    # min ground area: the disc is ~11300 px * 0.008 m^2 = ~90 m^2; 100 m^2 drops it
    cands = extract_candidates(labels, K, 40.0, min_area_px=100, min_area_m2=100.0)
    assert {c.class_name for c in cands} == {"paved", "grass"}


def test_separate_regions_of_one_class_are_separate_candidates():
    labels = np.zeros((100, 100), np.uint8)
    labels[10:30, 10:30] = PAVED
    labels[60:90, 60:90] = PAVED
    cands = extract_candidates(labels, min_area_px=50)
    assert sorted(c.area_px for c in cands) == [400, 900]
    assert cands[0].area_px == 900, "the larger of two equal-class squares should score higher"


def test_empty_and_bad_inputs():
    assert extract_candidates(np.zeros((10, 10), np.uint8)) == []
    with pytest.raises(CandidateInputError, match="2-D"):
        extract_candidates(np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(CandidateInputError, match="empty"):
        extract_candidates(np.zeros((0, 10), np.uint8))
    with pytest.raises(CandidateInputError, match="uint8"):
        extract_candidates(np.zeros((10, 10), np.int32))
    with pytest.raises(CandidateInputError, match="altitude"):
        extract_candidates(np.zeros((10, 10), np.uint8), K, -1.0)
    with pytest.raises(CandidateInputError, match="intrinsics"):
        extract_candidates(np.zeros((10, 10), np.uint8), np.eye(2), 10.0)


def test_large_masks_are_searched_subsampled_with_full_resolution_results():
    # a 512x1024 mask: a rotated paved rectangle, a grass disc and a sand strip on water
    import cv2

    h, w = 512, 1024
    labels = np.full((h, w), WATER, np.uint8)
    box = cv2.boxPoints(((300.0, 250.0), (360.0, 180.0), 20.0)).astype(np.int32)
    cv2.fillPoly(labels, [box], PAVED)
    cv2.circle(labels, (760, 200), 90, GRASS, -1)
    labels[420:470, 100:900] = SAND
    K = np.array([[700.0, 0, w / 2], [0, 700.0, h / 2], [0, 0, 1]])
    full = extract_candidates(labels, K, 30.0, min_area_px=200)
    fast = extract_candidates(labels, K, 30.0, min_area_px=200, max_pixels=131_072)
    assert [c.class_index for c in fast] == [c.class_index for c in full] == [PAVED, GRASS, SAND]
    for a, b in zip(full, fast, strict=True):
        assert abs(b.area_px - a.area_px) <= 0.02 * a.area_px, (a.class_name, a.area_px, b.area_px)
        assert abs(b.area_m2 - a.area_m2) <= 0.02 * a.area_m2
        assert np.hypot(*np.subtract(b.centroid_px, a.centroid_px)) <= 1.0, (a.centroid_px, b.centroid_px)
        assert np.hypot(*np.subtract(b.centroid_offset_m, a.centroid_offset_m)) <= 0.05
        # each edge is sampled every s = 2 px, and the full-resolution opening trims a pixel more
        assert np.abs(np.subtract(b.bbox_xywh, a.bbox_xywh)).max() <= 3, (a.bbox_xywh, b.bbox_xywh)
        assert np.hypot(*np.subtract(b.rotated_rect[0], a.rotated_rect[0])) <= 1.5
        assert np.abs(np.subtract(b.rotated_rect[1], a.rotated_rect[1])).max() <= 3.0, (a.rotated_rect, b.rotated_rect)
        assert abs(b.compactness - a.compactness) <= 0.03 and abs(b.score - a.score) <= 0.01
    # under the limit nothing changes
    small = labels[::2, ::2].copy()
    assert extract_candidates(small, min_area_px=50, max_pixels=131_072) == extract_candidates(small, min_area_px=50)
