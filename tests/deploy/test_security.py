"""Secure bus (deploy/zenoh/secure/): mutual TLS on every link and the router's access control.

Real Zenoh sessions on loopback: the router runs from the shipped router.json5 and every client
from its shipped file, with certificates from tools/certs.py and only the paths and port
rewritten. Each denial test has a positive control on the same subscriber, so "nothing arrived"
means the router dropped it, not that routing was not up yet.
"""

from __future__ import annotations

import re
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from secure_bus import Net, render
from support.net import free_port

from services.runtime import (
    Bus,
    BusError,
    Fifo,
    LivelinessWatcher,
    ZenohSettings,
    declare_alive,
    open_session,
)
from shared_schema import Keys, decode_as
from shared_schema.keys import IMU
from shared_schema.messages import ImuBatch, OperatorCommand
from tools import certs

KEYS = Keys("t1")
SETTLE_S = 0.3  # declarations reach the router and back
DENY_WAIT_S = 0.5  # how long after the control sample a denied one would still have to arrive


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tls")
    certs.generate(out, certs.parse_hosts("compute,vision,ground-op,ground-obs"))
    return out


@pytest.fixture
def net(pki, tmp_path):
    n = Net(pki, tmp_path)
    try:
        yield n
    finally:
        n.close()


def _listen(session: zenoh.Session, key: str) -> Fifo:
    got: Fifo = Fifo()
    session.declare_subscriber(key, lambda s: got.put((str(s.key_expr), s.payload.to_bytes())))
    return got


def _abort(operator: str, request_id: int) -> bytes:
    return OperatorCommand(stamp_ns=time.time_ns(), command="abort", operator=operator,
                           request_id=request_id).encode()


def _imu(n: int = 4) -> ImuBatch:
    t = time.time_ns() + np.arange(n, dtype=np.int64) * 2_500_000
    return ImuBatch("imu", t, np.zeros((n, 3)), np.tile([0.0, 0.0, 9.81], (n, 1)))


def _received(fifo: Fifo, wait_s: float) -> list[tuple[str, bytes]]:
    time.sleep(wait_s)
    return fifo.drain()


def test_operator_abort_reaches_compute(net):
    flight = net.open("compute-client.json5")
    got = _listen(flight, KEYS.gcs_command())
    op = net.open("ground-operator.json5")
    pub = op.declare_publisher(KEYS.gcs_command("abort"))
    time.sleep(SETTLE_S)
    data = _abort("alice", 7)
    pub.put(data)
    item = got.take(5.0)
    assert item is not None, "the operator's abort never reached the compute host"
    key, payload = item
    assert key == KEYS.gcs_command("abort") and payload == data
    cmd = decode_as(OperatorCommand, payload)
    assert (cmd.command, cmd.operator, cmd.request_id) == ("abort", "alice", 7)


def test_observer_command_is_dropped(net):
    flight = net.open("compute-client.json5")
    got = _listen(flight, KEYS.gcs_command())
    obs = net.open("ground-observer.json5")
    op = net.open("ground-operator.json5")
    obs_pub = obs.declare_publisher(KEYS.gcs_command("abort"))
    time.sleep(SETTLE_S)
    obs_pub.put(_abort("mallory", 1))
    obs.put(KEYS.gcs_command("land_now"), _abort("mallory", 2))
    control = _abort("alice", 3)
    op.put(KEYS.gcs_command("abort"), control)
    first = got.take(5.0)
    assert first is not None and first[1] == control, f"control command did not arrive first: {first}"
    late = _received(got, DENY_WAIT_S)
    assert late == [], f"observer commands got through: {late}"


def test_observer_and_operator_cannot_write_outside_commands(net):
    mapping = net.open("compute-client.json5")
    got = _listen(mapping, KEYS.all())
    obs = net.open("ground-observer.json5")
    op = net.open("ground-operator.json5")
    vision = net.open("vision-client.json5")
    time.sleep(SETTLE_S)
    fake = _imu().encode()
    obs.put(KEYS.topic(IMU), fake)
    op.put(KEYS.topic(IMU), fake)
    op.put(KEYS.health("flight"), b"forged")
    obs.put("uav/other/flight/state", b"forged")
    control = _imu().encode()
    vision.put(KEYS.topic(IMU), control)
    first = got.take(5.0)
    assert first is not None and first[1] == control, f"onboard control sample did not arrive first: {first}"
    late = [k for k, _ in _received(got, DENY_WAIT_S)]
    assert late == [], f"ground writes outside gcs/command got through on {late}"


def test_onboard_sensor_data_flows_to_compute_and_ground(net):
    mapping = net.open("compute-client.json5")
    vision = net.open("vision-client.json5")
    obs = net.open("ground-observer.json5")
    onboard_rx: Fifo = Fifo()
    ground_rx: Fifo = Fifo()
    Bus(mapping, KEYS).subscribe(IMU, onboard_rx.put)
    Bus(obs, KEYS).subscribe(IMU, ground_rx.put)
    pub = Bus(vision, KEYS).publisher(IMU)
    time.sleep(SETTLE_S)
    msg = _imu(8)
    pub.put(msg)
    a, b = onboard_rx.take(5.0), ground_rx.take(5.0)
    assert a is not None, "vision's IMU batch did not reach the compute host"
    assert b is not None, "the observer cannot read onboard data"
    np.testing.assert_array_equal(a.stamp_ns, msg.stamp_ns)
    np.testing.assert_array_equal(b.accel_mps2, msg.accel_mps2)


def test_onboard_host_cannot_forge_operator_commands(net):
    flight = net.open("compute-client.json5")
    got = _listen(flight, KEYS.gcs_command())
    vision = net.open("vision-client.json5")
    op = net.open("ground-operator.json5")
    time.sleep(SETTLE_S)
    vision.put(KEYS.gcs_command("abort"), _abort("vision", 1))
    control = _abort("alice", 2)
    op.put(KEYS.gcs_command("abort"), control)
    first = got.take(5.0)
    assert first is not None and first[1] == control, f"control command did not arrive first: {first}"
    assert _received(got, DENY_WAIT_S) == [], "an onboard host forged an operator command"


def test_ground_sees_onboard_liveliness(net):
    flight = net.open("compute-client.json5")
    obs = net.open("ground-observer.json5")
    watcher = LivelinessWatcher(obs, KEYS)
    token = declare_alive(flight, KEYS, "flight")
    try:
        assert watcher.wait_for("flight", True, 5.0), "observer did not see flight's liveliness token"
        token.undeclare()
        assert watcher.wait_for("flight", False, 5.0), "observer did not see flight's token go"
    finally:
        watcher.close()


@pytest.mark.parametrize("ground", ["ground-observer.json5", "ground-operator.json5"])
def test_ground_station_liveliness_reaches_compute_but_cannot_forge_a_service(net, ground):
    # the vehicle counts ground stations by their gcs/alive token (mission.gcs_lost_action);
    # the same ground session's token on alive/flight (an onboard service's) must not arrive
    flight = net.open("compute-client.json5")
    gcs = net.open(ground)
    stations = LivelinessWatcher(flight, KEYS, ground_stations=True)
    services = LivelinessWatcher(flight, KEYS)
    forged = gcs.liveliness().declare_token(KEYS.alive("mapping"))
    token = gcs.liveliness().declare_token(KEYS.gcs_alive("station-1"))
    try:
        assert stations.wait_for("station-1", True, 5.0), "compute did not see the ground station's token"
        time.sleep(DENY_WAIT_S)  # the forged token was declared first: it had the longer time
        assert not services.is_alive("mapping"), "a ground station declared an onboard service alive"
        token.undeclare()
        assert stations.wait_for("station-1", False, 5.0), "compute did not see the ground station go"
    finally:
        forged.undeclare()
        stations.close()
        services.close()


def _rogue_pki(tmp: Path) -> Path:
    out = tmp / "rogue"
    certs.generate(out, certs.parse_hosts("ground-op=operator"))  # same CN, other CA
    return out


def test_client_with_cert_from_another_ca_is_refused(net, tmp_path):
    rogue = _rogue_pki(tmp_path)
    flight = net.open("compute-client.json5")
    got = _listen(flight, KEYS.all())
    t0 = time.monotonic()
    with pytest.raises(BusError):
        # trusts the real CA (so it accepts the router) but presents a rogue certificate
        net.open("ground-operator.json5", retry_s=1.0, **{
            f"{net.pki}/ground-op.pem": f"{rogue}/ground-op.pem",
            f"{net.pki}/ground-op.key": f"{rogue}/ground-op.key",
        })
    assert time.monotonic() - t0 < 10.0
    assert got.drain() == []


def test_client_trusting_another_ca_refuses_the_router(net, tmp_path):
    rogue = _rogue_pki(tmp_path)
    with pytest.raises(BusError):
        net.open("ground-operator.json5", retry_s=1.0, **{f"{net.pki}/ca.pem": f"{rogue}/ca.pem"})


def test_client_without_certificate_is_refused(net):
    with pytest.raises(BusError):
        net.open("ground-operator.json5", retry_s=1.0, **{
            "enable_mtls: true,": "enable_mtls: false,",
            f'connect_certificate: "{net.pki}/ground-op.pem",': "",
            f'connect_private_key: "{net.pki}/ground-op.key",': "",
        })


def test_plain_tcp_client_is_refused(net):
    with pytest.raises(BusError):
        open_session(ZenohSettings(mode="client", connect=[f"tcp/127.0.0.1:{net.port}"]), retry_s=1.0)


def test_router_refuses_plain_tcp_even_if_asked(pki, tmp_path):
    # a listener on tcp/ next to the tls/ one is rejected by the tls-only protocol whitelist
    path = render("router.json5", pki, free_port(), tmp_path,
                  **{'endpoints: ["tls/127.0.0.1:': f'endpoints: ["tcp/127.0.0.1:{free_port()}", "tls/127.0.0.1:'})
    tcp_port = int(re.search(r"tcp/127\.0\.0\.1:(\d+)", path.read_text()).group(1))
    try:
        router = zenoh.open(zenoh.Config.from_file(str(path)))
    except zenoh.ZError:
        return  # refusing to start at all is fine too
    try:
        with pytest.raises(BusError):
            open_session(ZenohSettings(mode="client", connect=[f"tcp/127.0.0.1:{tcp_port}"]), retry_s=1.0)
    finally:
        router.close()


def test_unlisted_common_name_gets_nothing(net, tmp_path):
    # a certificate from the right CA whose CN is in no subject: default deny, both ways
    certs.generate(net.pki, certs.parse_hosts("stranger=observer"))
    mapping = net.open("compute-client.json5")
    got = _listen(mapping, KEYS.all())
    stranger = net.open("ground-observer.json5", **{"ground-obs.": "stranger."})
    s_got = _listen(stranger, KEYS.all())
    vision = net.open("vision-client.json5")
    time.sleep(SETTLE_S)
    stranger.put(KEYS.topic(IMU), b"x")
    control = _imu().encode()
    vision.put(KEYS.topic(IMU), control)
    first = got.take(5.0)
    assert first is not None and first[1] == control
    assert _received(got, DENY_WAIT_S) == [], "a put from an unlisted CN got through"
    leaked = [k for k, v in s_got.drain() if v == control]  # its own put comes back locally
    assert leaked == [], "an unlisted CN received onboard data"
