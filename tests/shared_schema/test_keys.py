import pytest

from shared_schema.keys import CAMERA_IMAGE, MAPPING_SITES, TOPICS, Keys


def test_keys_are_built_under_the_vehicle_prefix():
    k = Keys("uav1")
    assert k.topic(CAMERA_IMAGE) == "uav/uav1/sensors/camera/image"
    assert k.topic(MAPPING_SITES) == "uav/uav1/mapping/landing_sites"
    assert k.gcs_command("abort") == "uav/uav1/gcs/command/abort"
    assert k.alive("vision") == "uav/uav1/alive/vision"
    assert k.service_of_alive_key("uav/uav1/alive/vision") == "vision"
    assert k.service_of_alive_key("uav/uav2/alive/vision") is None
    assert len({t.suffix for t in TOPICS}) == len(TOPICS)


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "x" * 65, "uav 1"])
def test_bad_vehicle_ids_are_refused(bad):
    with pytest.raises(ValueError, match="vehicle_id"):
        Keys(bad)
