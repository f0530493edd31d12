"""TLS material for the bus: one CA, and a certificate + key per host, for Zenoh's mutual TLS.

    python -m tools.certs --out /etc/lars/tls --hosts compute,vision,ground-op,ground-obs
    python -m tools.certs --out DIR --hosts gcs-laptop=operator --san compute=192.168.10.1

Each host certificate carries its name as the subject common name (CN). The router's access
control identifies a link by that CN (`cert_common_names` in deploy/zenoh/secure/router.json5),
so the CN *is* the role binding: `compute` and `vision` are onboard hosts, `ground-op` an
operator station, `ground-obs` an observer. A host `NAME=ROLE` records the role in the
certificate's OU (for people reading it; the ACL only looks at the CN).

Subject alternative names: the host name, `localhost` and IP 127.0.0.1 always (loopback
links and tests), plus whatever `--san HOST=NAME_OR_IP` adds (the address a client dials must
be among the router's SANs: rustls checks it when `verify_name_on_connect` is on).
Every certificate is valid for both server and client authentication, so any host can be
either end of a link.

Files in --out: ca.pem, ca.key, <host>.pem, <host>.key (keys mode 0600). An existing CA in
--out is reused (so hosts can be added later) and existing host files are left alone unless
--force is given. Keys are ECDSA P-256, PKCS#8 PEM.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import logging
import os
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger(__name__)

DEFAULT_HOSTS = "compute,vision,ground-op,ground-obs"
ROLES = ("onboard", "operator", "observer")
DEFAULT_ROLE = {"compute": "onboard", "vision": "onboard", "ground-op": "operator", "ground-obs": "observer"}
_NAME = re.compile(r"^[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?$")


class CertError(ValueError):
    """Bad arguments or unreadable existing material; the message says which."""


@dataclass
class HostSpec:
    name: str
    role: str
    sans: list[str] = field(default_factory=list)


def _crypto():
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ModuleNotFoundError as e:
        raise SystemExit("lars certs needs the 'cryptography' package: pip install cryptography") from e
    return x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID


def parse_hosts(text: str, sans: list[str] | None = None) -> list[HostSpec]:
    """'compute,vision,gcs=operator' -> host specs; '--san host=name' entries add SANs."""
    hosts: dict[str, HostSpec] = {}
    for item in (s.strip() for s in text.split(",")):
        if not item:
            continue
        name, _, role = item.partition("=")
        name, role = name.strip(), role.strip()
        if not _NAME.match(name):
            raise CertError(f"host name {name!r} must be a DNS label (letters, digits, '-')")
        if not role:
            role = DEFAULT_ROLE.get(name) or ("operator" if name.startswith("ground-op") else
                                              "observer" if name.startswith("ground") else "onboard")
        if role not in ROLES:
            raise CertError(f"host {name}: role {role!r} is not one of {', '.join(ROLES)}")
        if name in hosts:
            raise CertError(f"host {name} given twice")
        hosts[name] = HostSpec(name, role)
    if not hosts:
        raise CertError("no hosts given")
    for s in sans or []:
        host, sep, value = s.partition("=")
        if not sep or host not in hosts or not value:
            raise CertError(f"--san {s!r}: expected HOST=NAME_OR_IP with HOST one of {', '.join(hosts)}")
        hosts[host].sans.append(value)
    return list(hosts.values())


def _san_list(x509, spec: HostSpec):
    names, ips = [spec.name, "localhost"], ["127.0.0.1"]
    for v in spec.sans:
        try:
            ips.append(str(ipaddress.ip_address(v)))
        except ValueError:
            names.append(v)
    out = [x509.DNSName(n) for n in dict.fromkeys(names)]
    out += [x509.IPAddress(ipaddress.ip_address(i)) for i in dict.fromkeys(ips)]
    return out


def _write(path: Path, data: bytes, private: bool) -> None:
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def _load_ca(out: Path):
    x509, _, serialization, _, _, _ = _crypto()
    try:
        cert = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
        key = serialization.load_pem_private_key((out / "ca.key").read_bytes(), password=None)
    except (ValueError, TypeError) as e:
        raise CertError(f"{out}/ca.pem or ca.key is not a readable PEM certificate/key: {e}") from e
    if cert.public_key().public_numbers() != key.public_key().public_numbers():
        raise CertError(f"{out}/ca.key does not belong to {out}/ca.pem")
    return cert, key


def make_ca(out: Path, name: str = "LARS bus CA", days: int = 3650):
    x509, hashes, serialization, ec, _, NameOID = _crypto()
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name),
                         x509.NameAttribute(NameOID.ORGANIZATION_NAME, "LARS")])
    now = dt.datetime.now(dt.timezone.utc)
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject).issuer_name(subject).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                     content_commitment=False, key_encipherment=False, data_encipherment=False,
                                     key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    _write(out / "ca.key", key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                             serialization.NoEncryption()), private=True)
    _write(out / "ca.pem", cert.public_bytes(serialization.Encoding.PEM), private=False)
    return cert, key


def make_host(out: Path, spec: HostSpec, ca_cert, ca_key, days: int = 825) -> tuple[Path, Path]:
    x509, hashes, serialization, ec, EKU, NameOID = _crypto()
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.timezone.utc)
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, spec.name),
                         x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, spec.role),
                         x509.NameAttribute(NameOID.ORGANIZATION_NAME, "LARS")])
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject).issuer_name(ca_cert.subject).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_encipherment=False, key_cert_sign=False,
                                     crl_sign=False, content_commitment=False, data_encipherment=False,
                                     key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage([EKU.SERVER_AUTH, EKU.CLIENT_AUTH]), critical=False)
        .add_extension(x509.SubjectAlternativeName(_san_list(x509, spec)), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    key_path, cert_path = out / f"{spec.name}.key", out / f"{spec.name}.pem"
    _write(key_path, key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                       serialization.NoEncryption()), private=True)
    _write(cert_path, cert.public_bytes(serialization.Encoding.PEM), private=False)
    return cert_path, key_path


def generate(out: str | Path, hosts: list[HostSpec], force: bool = False, ca_name: str = "LARS bus CA",
             days: int = 825) -> dict[str, Path]:
    """Make (or reuse) the CA in `out` and a certificate per host. Returns name -> path written."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    have_ca = (out / "ca.pem").exists() and (out / "ca.key").exists()
    if have_ca and not force:
        ca_cert, ca_key = _load_ca(out)
        log.info("reusing CA %s", out / "ca.pem")
    else:
        ca_cert, ca_key = make_ca(out, ca_name)
        written["ca"] = out / "ca.pem"
        log.info("new CA %s", out / "ca.pem")
    for spec in hosts:
        if (out / f"{spec.name}.pem").exists() and not force and have_ca:
            log.info("keeping existing %s (use --force to replace)", out / f"{spec.name}.pem")
            continue
        cert_path, _ = make_host(out, spec, ca_cert, ca_key, days)
        written[spec.name] = cert_path
        log.info("%s: CN=%s role=%s", cert_path, spec.name, spec.role)
    return written


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="lars certs", description="CA and per-host certificates for Zenoh mTLS")
    p.add_argument("--out", required=True, help="directory for ca.pem, ca.key, <host>.pem, <host>.key")
    p.add_argument("--hosts", default=DEFAULT_HOSTS,
                   help=f"comma-separated HOST or HOST=ROLE (roles: {', '.join(ROLES)}); default {DEFAULT_HOSTS}")
    p.add_argument("--san", action="append", default=[], metavar="HOST=NAME_OR_IP",
                   help="extra subject alternative name for a host (repeatable), e.g. compute=192.168.10.1")
    p.add_argument("--days", type=int, default=825, help="host certificate lifetime in days")
    p.add_argument("--force", action="store_true", help="new CA and certificates even if files exist")
    args = p.parse_args(argv)
    if logging.getLogger().handlers == []:
        logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    try:
        if args.days <= 0:
            raise CertError("--days must be positive")
        written = generate(args.out, parse_hosts(args.hosts, args.san), force=args.force, days=args.days)
    except (CertError, OSError) as e:
        sys.stderr.write(f"lars certs: {e}\n")
        return 2
    sys.stdout.write("".join(f"{name}\t{path}\n" for name, path in written.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
