"""tools/certs.py: CA and host certificates fit for Zenoh's rustls mTLS (the bus tests in
tests/deploy/test_security.py use them on real links)."""

from __future__ import annotations

import ipaddress
import stat

import pytest
from cryptography import x509
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from tools import certs


def _cert(path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def test_default_hosts_signed_by_ca_with_sans_and_roles(tmp_path, capsys):
    assert certs.main(["--out", str(tmp_path), "--san", "compute=192.168.10.1", "--san", "compute=uav1-compute"]) == 0
    ca = _cert(tmp_path / "ca.pem")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    roles = {}
    for host in ("compute", "vision", "ground-op", "ground-obs"):
        c = _cert(tmp_path / f"{host}.pem")
        c.verify_directly_issued_by(ca)  # raises if the signature or issuer is wrong
        assert c.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == host
        roles[host] = c.subject.get_attributes_for_oid(NameOID.ORGANIZATIONAL_UNIT_NAME)[0].value
        assert not c.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        eku = c.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH} <= set(eku)
        san = c.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert {host, "localhost"} <= set(san.get_values_for_type(x509.DNSName))
        assert ipaddress.ip_address("127.0.0.1") in san.get_values_for_type(x509.IPAddress)
        key = (tmp_path / f"{host}.key").read_bytes()
        assert key.startswith(b"-----BEGIN PRIVATE KEY-----"), "key is not PKCS#8 PEM"
        assert stat.S_IMODE((tmp_path / f"{host}.key").stat().st_mode) == 0o600
    assert roles == {"compute": "onboard", "vision": "onboard", "ground-op": "operator", "ground-obs": "observer"}
    san = _cert(tmp_path / "compute.pem").extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert ipaddress.ip_address("192.168.10.1") in san.get_values_for_type(x509.IPAddress)
    assert "uav1-compute" in san.get_values_for_type(x509.DNSName)
    assert stat.S_IMODE((tmp_path / "ca.key").stat().st_mode) == 0o600
    assert "compute\t" in capsys.readouterr().out


def test_existing_ca_is_reused_and_hosts_kept_unless_forced(tmp_path):
    certs.generate(tmp_path, certs.parse_hosts("compute"))
    ca1, c1 = (tmp_path / "ca.pem").read_bytes(), (tmp_path / "compute.pem").read_bytes()
    written = certs.generate(tmp_path, certs.parse_hosts("compute,gcs2=operator"))
    assert set(written) == {"gcs2"}
    assert (tmp_path / "ca.pem").read_bytes() == ca1 and (tmp_path / "compute.pem").read_bytes() == c1
    _cert(tmp_path / "gcs2.pem").verify_directly_issued_by(_cert(tmp_path / "ca.pem"))
    written = certs.generate(tmp_path, certs.parse_hosts("compute"), force=True)
    assert set(written) == {"ca", "compute"}
    assert (tmp_path / "ca.pem").read_bytes() != ca1
    _cert(tmp_path / "compute.pem").verify_directly_issued_by(_cert(tmp_path / "ca.pem"))


def test_keys_are_p256(tmp_path):
    from cryptography.hazmat.primitives import serialization

    certs.generate(tmp_path, certs.parse_hosts("vision"))
    key = serialization.load_pem_private_key((tmp_path / "vision.key").read_bytes(), password=None)
    assert isinstance(key, ec.EllipticCurvePrivateKey) and key.curve.name == "secp256r1"
    assert key.public_key().public_numbers() == _cert(tmp_path / "vision.pem").public_key().public_numbers()


@pytest.mark.parametrize("argv, words", [
    (["--hosts", "bad_name"], "DNS label"),
    (["--hosts", "gcs=admin"], "role"),
    (["--hosts", "a,a"], "twice"),
    (["--hosts", ","], "no hosts"),
    (["--hosts", "compute", "--san", "vision=1.2.3.4"], "--san"),
    (["--days", "0"], "--days"),
])
def test_bad_arguments_give_a_clear_error(tmp_path, capsys, argv, words):
    assert certs.main(["--out", str(tmp_path / "o"), *argv]) == 2
    assert words in capsys.readouterr().err


def test_mismatched_existing_ca_is_reported(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    certs.generate(a, certs.parse_hosts("compute"))
    certs.generate(b, certs.parse_hosts("compute"))
    (a / "ca.key").write_bytes((b / "ca.key").read_bytes())
    assert certs.main(["--out", str(a), "--hosts", "vision"]) == 2
    assert "does not belong" in capsys.readouterr().err
    (a / "ca.pem").write_text("not a certificate")
    assert certs.main(["--out", str(a), "--hosts", "vision"]) == 2
    assert "not a readable PEM" in capsys.readouterr().err
