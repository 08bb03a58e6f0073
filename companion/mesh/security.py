"""Authenticated, authorised mesh: fleet key material, Zenoh TLS (mTLS) and access control.

One certificate authority (CA) per fleet signs one certificate per agent (common name
``agent-<id>``) and per operator (common name ``operator`` by default). Every Zenoh link is TLS
with mutual authentication: a node without a certificate signed by the fleet CA cannot open a
link. On top, every session enforces an access-control list on what it *receives* (ingress):
the identity ``agent-<i>`` may publish only ``<base>/agent/<i>/**`` and declare only the
liveliness token ``<base>/alive/<i>`` (and answer the preflight doctor on
``<base>/agent/<i>/doctor``); only an operator identity may publish ``<base>/cmd``.
Samples that break the rule are dropped by the receiving Zenoh session before any callback
(an agent never trusts the sender's own configuration). Which side enforces what, as measured
(tests/test_mesh_secure.py): ``egress`` rules run in the *sending* session, so they only bind
an honest sender (an attacker with a valid agent certificate simply leaves them out); the
``ingress`` rules of the *receiving* session are the protection, and they hold against a sender
with no access control at all. In peer mode (zenoh >= 1.9 peers do not relay, gossip off) a
sample arrives on a direct link from its sender, so the link's certificate names the sender.

File names in a keys directory (:func:`generate_fleet_keys`):

* ``ca.pem``: the fleet CA certificate (deploy on every node).
* ``ca.key``: the CA private key (keep it offline: only needed to issue more certificates).
* ``agent-<id>.pem`` / ``agent-<id>.key``: agent ``id``'s certificate and private key.
* ``<operator>.pem`` / ``<operator>.key``: an operator's certificate and private key.

Private keys are written with mode 0600. Keys are ECDSA P-256, certificates X.509 v3.
"""

from __future__ import annotations

import datetime as _dt
import ipaddress
import os
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

CA_CERT = "ca.pem"
CA_KEY = "ca.key"
DEFAULT_OPERATOR = "operator"
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def agent_name(agent_id: int) -> str:
    """Certificate common name (and file stem) of agent ``agent_id``: ``agent-<id>``."""
    return f"agent-{int(agent_id)}"


def check_identity_name(name: str, what: str = "operator name") -> str:
    """``name`` if usable as a certificate common name and a file stem, else ValueError."""
    if not _NAME_RE.match(name) or name.startswith("agent-") or name == "ca":
        raise ValueError(
            f"{what} {name!r}: use 1-64 letters, digits, '_', '.', '-' (not 'ca', not 'agent-*')"
        )
    return name


@dataclass(frozen=True)
class TlsIdentity:
    """The TLS material one Zenoh session uses: the fleet CA, its own certificate and key."""

    ca: Path
    certificate: Path
    private_key: Path

    def check(self, where: str) -> None:
        """Raise ValueError (one line naming ``where`` and the file) if a file is missing,
        unreadable, not PEM, or the key does not belong to the certificate."""
        from cryptography import x509
        from cryptography.hazmat.primitives import serialization

        loaded: dict[str, Any] = {}
        for label, path in (
            ("CA certificate", self.ca),
            ("certificate", self.certificate),
            ("private key", self.private_key),
        ):
            if not path.is_file():
                raise ValueError(
                    f"{where}: {label} {path} not found; create the fleet keys with "
                    "`companion keys MISSION --out DIR`"
                )
            try:
                data = path.read_bytes()
            except OSError as exc:
                raise ValueError(
                    f"{where}: {label} {path} unreadable ({exc.strerror}); fix its permissions"
                ) from None
            try:
                if label == "private key":
                    loaded[label] = serialization.load_pem_private_key(data, password=None)
                else:
                    loaded[label] = x509.load_pem_x509_certificate(data)
            except (ValueError, TypeError):
                raise ValueError(
                    f"{where}: {label} {path} is not an unencrypted PEM {label}; recreate it "
                    "with `companion keys MISSION --out DIR --force`"
                ) from None
        pub = serialization.PublicFormat.SubjectPublicKeyInfo
        enc = serialization.Encoding.DER
        if loaded["certificate"].public_key().public_bytes(enc, pub) != loaded[
            "private key"
        ].public_key().public_bytes(enc, pub):
            raise ValueError(
                f"{where}: private key {self.private_key} does not belong to certificate "
                f"{self.certificate}; use the pair written together by `companion keys`"
            )


def identity_in(keys_dir: Path, name: str) -> TlsIdentity:
    """The :class:`TlsIdentity` of ``name`` (``agent-<id>`` or an operator) in ``keys_dir``."""
    return TlsIdentity(
        ca=keys_dir / CA_CERT,
        certificate=keys_dir / f"{name}.pem",
        private_key=keys_dir / f"{name}.key",
    )


def tls_link_config(identity: TlsIdentity) -> dict[str, Any]:
    """The ``transport.link.tls`` section of a Zenoh config for mutual TLS with ``identity``.

    The same certificate serves both ends of a link (listen and connect). The peer's address is
    not checked against its certificate (``verify_name_on_connect`` off): a fleet's addresses
    change (DHCP, field radios) and the identity that matters is the common name, which the
    access control checks on every received message.
    """
    cert, key, ca = str(identity.certificate), str(identity.private_key), str(identity.ca)
    return {
        "root_ca_certificate": ca,
        "listen_certificate": cert,
        "listen_private_key": key,
        "connect_certificate": cert,
        "connect_private_key": key,
        "enable_mtls": True,
        "verify_name_on_connect": False,
    }


_ALL_MESSAGES = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
]


def access_control_config(
    base_key: str, agent_ids: Sequence[int], operators: Iterable[str] = (DEFAULT_OPERATOR,)
) -> dict[str, Any]:
    """The ``access_control`` section of a Zenoh config for the fleet of ``agent_ids``.

    Default deny. Ingress (what this session accepts from a remote identity): ``agent-<i>``
    may put/delete ``<base>/agent/<i>/**`` and declare the token ``<base>/alive/<i>``; an
    operator may put ``<base>/cmd``; every fleet identity may subscribe / watch liveliness
    under ``<base>/**``; every fleet identity may query ``<base>/agent/*/doctor`` and only
    ``agent-<i>`` declare that queryable and reply on ``<base>/agent/<i>/doctor``
    (``companion doctor``, :mod:`companion.mesh.doctor`). Egress (what this session sends) is
    allowed to every fleet identity.
    """
    ops = [check_identity_name(o) for o in operators]
    every = [agent_name(i) for i in agent_ids] + ops
    rules: list[dict[str, Any]] = [
        {
            "id": "egress",
            "permission": "allow",
            "flows": ["egress"],
            "messages": list(_ALL_MESSAGES),
            "key_exprs": [f"{base_key}/**"],
        },
        {
            "id": "watch",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
            "key_exprs": [f"{base_key}/**"],
        },
        {
            "id": "doctor-query",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["query"],
            "key_exprs": [f"{base_key}/agent/*/doctor"],
        },
        {
            "id": "cmd",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["put"],
            "key_exprs": [f"{base_key}/cmd"],
        },
    ]
    subjects: list[dict[str, Any]] = [
        {"id": "fleet", "cert_common_names": every},
        {"id": "operators", "cert_common_names": ops},
    ]
    policies: list[dict[str, Any]] = [
        {"id": "fleet", "rules": ["egress", "watch", "doctor-query"], "subjects": ["fleet"]},
        {"id": "operators", "rules": ["cmd"], "subjects": ["operators"]},
    ]
    for i in agent_ids:
        name = agent_name(i)
        rules.append(
            {
                "id": f"own-{i}",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": ["put", "delete"],
                "key_exprs": [f"{base_key}/agent/{i}/**"],
            }
        )
        rules.append(
            {
                "id": f"doctor-{i}",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": ["declare_queryable", "reply"],
                "key_exprs": [f"{base_key}/agent/{i}/doctor"],
            }
        )
        rules.append(
            {
                "id": f"alive-{i}",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": ["liveliness_token"],
                "key_exprs": [f"{base_key}/alive/{i}"],
            }
        )
        subjects.append({"id": name, "cert_common_names": [name]})
        policies.append(
            {"id": name, "rules": [f"own-{i}", f"alive-{i}", f"doctor-{i}"], "subjects": [name]}
        )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


# ---- key material ------------------------------------------------------------------------


def _write(path: Path, data: bytes, private: bool) -> None:
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if private else 0o644)
    try:
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)
    os.chmod(tmp, 0o600 if private else 0o644)
    os.replace(tmp, path)


def generate_fleet_keys(
    out_dir: Path,
    agent_ids: Sequence[int],
    operators: Sequence[str] = (DEFAULT_OPERATOR,),
    *,
    fleet: str = "fleet",
    days: int = 365,
    force: bool = False,
) -> list[Path]:
    """Create the fleet CA and one certificate + key per agent and operator in ``out_dir``.

    Returns the written paths. Raises FileExistsError (naming the first file) when a file
    would be overwritten and ``force`` is false; ValueError on a bad operator name. Validity
    ``days`` from now (UTC); certificates are usable as TLS server and client (both ends of a
    Zenoh link) and carry the subject alternative names ``localhost`` and ``127.0.0.1``.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    ops = [check_identity_name(o) for o in operators]
    names = [agent_name(i) for i in agent_ids] + ops
    if len(set(names)) != len(names):
        raise ValueError(f"identity names repeat: {names}")
    files = [out_dir / CA_CERT, out_dir / CA_KEY]
    for n in names:
        files += [out_dir / f"{n}.pem", out_dir / f"{n}.key"]
    if not force:
        for f in files:
            if f.exists():
                raise FileExistsError(str(f))
    out_dir.mkdir(parents=True, exist_ok=True)

    now = _dt.datetime.now(_dt.UTC) - _dt.timedelta(minutes=5)
    until = now + _dt.timedelta(days=days)

    def key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
        return key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, fleet),
            x509.NameAttribute(NameOID.COMMON_NAME, f"{fleet} CA"),
        ]
    )
    ca_cert = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now)
        .not_valid_after(until)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True, content_commitment=False, key_encipherment=False,
                data_encipherment=False, key_agreement=False, key_cert_sign=True, crl_sign=True,
                encipher_only=False, decipher_only=False,
            ),
            critical=True,
        )  # fmt: skip
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), False)
        .sign(ca_key, hashes.SHA256())
    )
    _write(out_dir / CA_KEY, key_pem(ca_key), private=True)
    _write(out_dir / CA_CERT, ca_cert.public_bytes(serialization.Encoding.PEM), private=False)
    san = x509.SubjectAlternativeName(
        [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
    )
    for n in names:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(
                x509.Name(
                    [
                        x509.NameAttribute(NameOID.ORGANIZATION_NAME, fleet),
                        x509.NameAttribute(NameOID.COMMON_NAME, n),
                    ]
                )
            )
            .issuer_name(ca_name)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now)
            .not_valid_after(until)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(
                x509.ExtendedKeyUsage(
                    [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
                ),
                critical=False,
            )
            .add_extension(san, critical=False)
            .add_extension(
                x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), False
            )
            .sign(ca_key, hashes.SHA256())
        )
        _write(out_dir / f"{n}.key", key_pem(key), private=True)
        _write(out_dir / f"{n}.pem", cert.public_bytes(serialization.Encoding.PEM), private=False)
    return files
