"""Site comparisons for replay tests: the same rule flight uses, and a bound tied to the limits."""

from __future__ import annotations

import numpy as np

from services.mapping.sites import search_sites


def retest(service, position_m, class_id: int):
    """Re-test a site by name in a mapping service's map, with the tolerance flight's re-test uses
    (`sites.target_radius_m`, `sites.target_relax`): a passing site of that class within the radius,
    with the hysteresis. A bare zero-radius re-test failed fresh-clone CI once ("near_edge"): a site
    at the edge of the landable region passes in one map and not in another a sweep or two apart."""
    sem, sc = service.semantic, service.config.sites
    return search_sites(sem.points().astype(np.float64), sem.best_label(), sem.confidence(),
                        service.site_config, target=(np.asarray(position_m, float), int(class_id)),
                        target_radius_m=sc.target_radius_m, target_relax=sc.target_relax)


def assert_as_good(site, best, cfg, what: str) -> None:
    """`site` (a re-tested candidate) is within a fifth of each limit of `best` (a published
    LandingSite) in roughness, slope and tipping torque. Not by eq. 5's score: a product of
    floored inverses, it spreads 2-6x between spots of one flat pad (each term near its floor)."""
    for name, got_v, best_v, limit in (("sigma_z_m", site.sigma_z_m, best.sigma_z_m, cfg.max_sigma_z_m),
                                       ("slope_rad", site.alpha_rad, best.slope_rad, np.radians(cfg.max_slope_deg)),
                                       ("torque_nm", site.torque_nm, best.torque_nm, cfg.torque_limit_nm)):
        assert got_v <= best_v + 0.2 * limit, (
            f"{what} is worse than the best site in {name}: {got_v:.4g} against {best_v:.4g} "
            f"(limit {limit:.4g}); site {site}, best {best}")
