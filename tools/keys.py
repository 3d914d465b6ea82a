"""``fts-keys``: the fleet CA and one certificate + private key per identity, for ``fleet-tls``.

    fts-keys --config FLEET.yaml --out DIR [--router-host HOST ...] [--only ID[,ID]] [--force]

Identities: every vehicle id of the fleet config, the ground station ``gcs``, the simulator
``sim`` and the ``router`` (its certificate names ``localhost``, ``127.0.0.1`` and every host of
the config's ``zenoh.connect`` / ``zenoh.listen`` and ``--router-host``, which the clients check
on connect). Files (``guidance.zenoh_session`` reads them by these names):

    DIR/ca.crt  DIR/ca.key           the fleet CA (keep ca.key offline once the fleet is made)
    DIR/<identity>.crt  .key         certificate (CN = identity) and its private key

Private keys are written mode 0600 and never printed or logged. An existing file is not
overwritten unless ``--force``; ``--only`` re-issues some identities with the existing CA (key
rotation, docs/security.md). Keys: ECDSA P-256; certificates valid ``--days`` (default 365).
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from guidance.exitcodes import ExitCode
from guidance.zenoh_session import (
    CA_CERT,
    GCS_IDENTITY,
    RESERVED_IDENTITIES,
    ROUTER_IDENTITY,
    SIM_IDENTITY,
    cert_file,
    endpoint_host,
    key_file,
)

from .common import ToolError, ToolParser, load_config

log = logging.getLogger(__name__)
CA_KEY = "ca.key"


def _write(path: Path, data: bytes, private: bool, force: bool) -> None:
    if path.exists() and not force:
        raise ToolError(f"{path} exists (give --force to replace it)")
    tmp = path.with_name(path.name + ".tmp")
    tmp.unlink(missing_ok=True)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600 if private else 0o644)
    try:
        os.write(fd, data)
    finally:
        os.close(fd)
    os.replace(tmp, path)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )


def _name(cn: str, fleet: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, f"fts-guidance fleet {fleet}"),
            x509.NameAttribute(NameOID.COMMON_NAME, cn),
        ]
    )


def _san(hosts: Sequence[str]) -> list[x509.GeneralName]:
    out: list[x509.GeneralName] = []
    for h in dict.fromkeys(hosts):
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            out.append(x509.DNSName(h))
    return out


def make_ca(fleet: str, days: int) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.timezone.utc)
    name = _name(f"fts-{fleet}-ca", fleet)
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(False, False, False, False, False, True, True, False, False),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def make_identity(
    identity: str,
    fleet: str,
    ca_key: ec.EllipticCurvePrivateKey,
    ca_cert: x509.Certificate,
    hosts: Sequence[str],
    days: int,
) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A leaf certificate: CN = identity (the ACL's subject), client and server auth, SAN =
    ``hosts`` (+ the identity as a DNS name)."""
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.timezone.utc)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(identity, fleet))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(True, False, True, False, True, False, False, False, False),
            critical=True,
        )
        .add_extension(
            x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.CLIENT_AUTH, ExtendedKeyUsageOID.SERVER_AUTH]
            ),
            critical=False,
        )
        .add_extension(x509.SubjectAlternativeName(_san([identity, *hosts])), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
            critical=False,
        )
        .sign(ca_key, hashes.SHA256())
    )
    return key, cert


def identities(vehicle_ids: Sequence[str]) -> list[str]:
    for vid in vehicle_ids:
        if vid in RESERVED_IDENTITIES:
            raise ToolError(f"vehicle id {vid!r} is reserved ({', '.join(RESERVED_IDENTITIES)})")
    return [*vehicle_ids, GCS_IDENTITY, SIM_IDENTITY, ROUTER_IDENTITY]


def make_keys(
    fleet: str,
    vehicle_ids: Sequence[str],
    out: Path,
    router_hosts: Sequence[str] = (),
    only: Sequence[str] = (),
    force: bool = False,
    days: int = 365,
) -> list[str]:
    """Write the CA (unless ``only``: then load it) and the identities' files; returns the
    identities written. ``ToolError`` names what is wrong."""
    names = identities(vehicle_ids)
    unknown = [x for x in only if x not in names]
    if unknown:
        raise ToolError(f"--only: {unknown} not identities of fleet {fleet!r} ({', '.join(names)})")
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    if only:
        try:
            ca_key = serialization.load_pem_private_key((out / CA_KEY).read_bytes(), None)
            ca_cert = x509.load_pem_x509_certificate((out / CA_CERT).read_bytes())
        except (OSError, ValueError) as exc:
            raise ToolError(f"{out}: cannot load the fleet CA ({type(exc).__name__})") from None
        if not isinstance(ca_key, ec.EllipticCurvePrivateKey):
            raise ToolError(f"{out / CA_KEY}: not an EC private key")
        force = True
    else:
        ca_key, ca_cert = make_ca(fleet, days)
        _write(out / CA_KEY, _key_pem(ca_key), True, force)
        _write(out / CA_CERT, ca_cert.public_bytes(serialization.Encoding.PEM), False, force)
    hosts = ["localhost", "127.0.0.1", *router_hosts]
    todo = list(only) or names
    for ident in todo:
        key, cert = make_identity(
            ident, fleet, ca_key, ca_cert, hosts if ident == ROUTER_IDENTITY else [], days
        )
        _write(key_file(out, ident), _key_pem(key), True, force)
        _write(cert_file(out, ident), cert.public_bytes(serialization.Encoding.PEM), False, force)
    return todo


def main(argv: Sequence[str] | None = None) -> int:
    p = ToolParser(prog="fts-keys", description=__doc__.split("\n\n")[0] if __doc__ else None)
    p.add_argument("--config", required=True, metavar="FLEET.yaml", help="the fleet config")
    p.add_argument("--out", required=True, metavar="DIR", help="where the keys go (mode 0700)")
    p.add_argument(
        "--router-host",
        action="append",
        default=[],
        metavar="HOST",
        help="an address the router is reached at (repeat); added to its certificate",
    )
    p.add_argument("--only", metavar="ID[,ID]", help="re-issue these identities (existing CA)")
    p.add_argument("--force", action="store_true", help="replace existing files")
    p.add_argument("--days", type=int, default=365, help="certificate validity [days]")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        if args.days < 1:
            raise ToolError(f"--days: {args.days} must be >= 1")
        cfg = load_config(args.config)
        hosts = [
            endpoint_host(ep)
            for ep in (*cfg.zenoh.connect, *cfg.zenoh.listen)
            if endpoint_host(ep) not in ("", "0.0.0.0", "::")
        ]
        only = [x.strip() for x in (args.only or "").split(",") if x.strip()]
        done = make_keys(
            cfg.fleet.name,
            [v.id for v in cfg.vehicles],
            Path(args.out),
            [*hosts, *args.router_host],
            only,
            args.force,
            args.days,
        )
    except ToolError as exc:
        print(f"fts-keys: {exc}", file=sys.stderr)
        return int(ExitCode.BAD_INPUT)
    print(f"fts-keys: wrote {', '.join(done)} to {args.out} (private keys mode 0600)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
