"""Fleet credentials and authorisation (issue 10; docs/security.md).

Off by default: without a `security: {credentials: DIR}` section every process talks plain TCP
and anyone who reaches the endpoints can read and publish anything. On:

* `init_credentials(DIR, cfg)` (`fiedler keys init`) makes a fleet CA (ECDSA P-256) and one
  certificate per process identity, common name = the identity: `agent-K`, `bridge-K`,
  `vcreate-K` (the virtual Create that publishes robot K's truth), `mocap`, `emulator`,
  `recorder`, `operator` (fiedler run, fiedler estop) and `router`. Every file is 0600 in a
  0700 directory.
* `load_identity(DIR, cn)` checks one identity before a process starts and raises
  SecurityError with one line when a file is missing, a certificate is expired, not yet valid,
  not issued by the fleet CA, or names another identity.
* `apply_security(zc, identity, acl)` makes the Zenoh config use TLS with mutual
  authentication (`transport.link.tls`, docs/runtime-facts.md §3) and the access-control rules of
  `acl_rules(cfg, keys)`: default deny; rules keyed on certificate common names (never zids,
  which are not authenticated). Only agent K may publish `cmd/K` and `agent/K/…`, only the
  mocap publishes poses, only bridge K (and virtual Create K) robot K's truth, only the operator
  an estop; each identity may subscribe to what it needs; the recorder and the operator read the
  whole fleet namespace. The same rules go on a router (`fiedler router --config`), where they
  matter most: rules apply per hop, and behind a router the router is the sender.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fiedler.agent.config import ConfigError, ExperimentConfig
from fiedler.agent.net import wire

CA_CERT = "ca.pem"
CA_KEY = "ca.key"
CA_NAME = "fiedler fleet CA"


class SecurityError(ConfigError):
    """A process cannot start securely (one line: what is wrong, and how to fix it)."""


@dataclass(frozen=True)
class Identity:
    """One process's credentials: its common name and the PEM files it needs."""

    cn: str
    ca: Path
    cert: Path
    key: Path


def identities(cfg: ExperimentConfig) -> list[str]:
    """Every common name a fleet of this config needs."""
    per_robot = [f"{role}-{rid}" for rid in cfg.robot_ids for role in ("agent", "bridge",
                                                                          "vcreate")]
    return [*per_robot, "mocap", "emulator", "recorder", "operator", "router"]


def credentials_dir(cfg: ExperimentConfig, config_path: str | Path | None) -> Path | None:
    """The credentials directory of `security.credentials` (relative: to the YAML's folder)."""
    d = cfg.security.credentials
    if d is None:
        return None
    p = Path(d).expanduser()
    if not p.is_absolute() and config_path is not None:
        p = Path(config_path).resolve().parent / p
    return p


# --------------------------------------------------------------------------- certificates


def init_credentials(directory: Path, names: Sequence[str], *, days: float = 365.0,
                     hosts: Iterable[str] = (), force: bool = False) -> list[Path]:
    """Make the fleet CA and one certificate per name; returns the files written.

    hosts: extra DNS names or IP addresses for the certificates' subjectAltName (the
    certificates always carry localhost and 127.0.0.1; peers do not verify names, the
    identity is the common name under the fleet CA). Refuses to overwrite a CA unless force.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    directory.mkdir(parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    if (directory / CA_CERT).exists() and not force:
        raise SecurityError(f"{directory / CA_CERT} exists: a new CA would lock out every "
                            "certificate made from the old one; use --force to replace it")
    now = dt.datetime.now(dt.UTC)
    not_after = now + dt.timedelta(days=days)
    # 5 min of clock skew allowed; a negative `days` (tests) gives an already expired set
    not_before = min(now - dt.timedelta(minutes=5), not_after - dt.timedelta(minutes=1))
    written: list[Path] = []

    def write(path: Path, data: bytes) -> None:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(path, 0o600)
        written.append(path)

    def pem_key(key: ec.EllipticCurvePrivateKey) -> bytes:
        return key.private_bytes(serialization.Encoding.PEM,
                                 serialization.PrivateFormat.PKCS8,
                                 serialization.NoEncryption())

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, CA_NAME)])
    ca = (x509.CertificateBuilder().subject_name(ca_subject).issuer_name(ca_subject)
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(not_before).not_valid_after(not_after)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(
              digital_signature=True, key_cert_sign=True, crl_sign=True,
              content_commitment=False, key_encipherment=False, data_encipherment=False,
              key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
          .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()),
                         critical=False)
          .sign(ca_key, hashes.SHA256()))
    write(directory / CA_KEY, pem_key(ca_key))
    write(directory / CA_CERT, ca.public_bytes(serialization.Encoding.PEM))
    alt: list[x509.GeneralName] = [x509.DNSName("localhost"),
                                   x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
    for h in hosts:
        try:
            alt.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            alt.append(x509.DNSName(h))
    for name in names:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
                .issuer_name(ca_subject).public_key(key.public_key())
                .serial_number(x509.random_serial_number())
                .not_valid_before(not_before).not_valid_after(not_after)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None),
                               critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]),
                               critical=False)
                .add_extension(x509.SubjectAlternativeName(alt), critical=False)
                .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(
                    ca_key.public_key()), critical=False)
                .sign(ca_key, hashes.SHA256()))
        write(directory / f"{name}.key", pem_key(key))
        write(directory / f"{name}.pem", cert.public_bytes(serialization.Encoding.PEM))
    return written


def load_identity(directory: Path, cn: str, *, now: dt.datetime | None = None) -> Identity:
    """Check one identity's files and certificate; SecurityError (one line) if unusable."""
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    ident = Identity(cn, directory / CA_CERT, directory / f"{cn}.pem", directory / f"{cn}.key")
    hint = f"make them with `fiedler keys init {directory} --config CONFIG`"
    for path in (ident.ca, ident.cert, ident.key):
        if not path.is_file():
            raise SecurityError(f"security is on but {path} is missing ({cn} cannot start); "
                                f"{hint}")
        if not os.access(path, os.R_OK):
            raise SecurityError(f"{path}: not readable by this user ({cn} cannot start)")
    try:
        ca = x509.load_pem_x509_certificate(ident.ca.read_bytes())
        cert = x509.load_pem_x509_certificate(ident.cert.read_bytes())
    except ValueError as err:
        raise SecurityError(f"{ident.cert}: not a PEM certificate ({err})") from None
    t = now or dt.datetime.now(dt.UTC)
    if t > cert.not_valid_after_utc:
        raise SecurityError(f"{ident.cert}: the certificate of {cn} expired on "
                            f"{cert.not_valid_after_utc:%Y-%m-%d %H:%M} UTC; {hint}")
    if t < cert.not_valid_before_utc:
        raise SecurityError(f"{ident.cert}: the certificate of {cn} is valid only from "
                            f"{cert.not_valid_before_utc:%Y-%m-%d %H:%M} UTC (clock wrong?)")
    if t > ca.not_valid_after_utc:
        raise SecurityError(f"{ident.ca}: the fleet CA expired on "
                            f"{ca.not_valid_after_utc:%Y-%m-%d %H:%M} UTC; {hint}")
    names = [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
    if names != [cn]:
        raise SecurityError(f"{ident.cert}: certificate is for {names}, not {cn}")
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, Exception) as err:  # InvalidSignature has no message
        raise SecurityError(f"{ident.cert}: not issued by the fleet CA {ident.ca} "
                            f"({type(err).__name__})") from None
    return ident


# --------------------------------------------------------------------------- access control


@dataclass(frozen=True)
class Grants:
    """What one identity may do: keys it publishes, keys it reads, its liveliness token."""

    publish: tuple[str, ...]
    read: tuple[str, ...]
    token: str | None = None


def grants(cfg: ExperimentConfig, keys: wire.KeySpace) -> dict[str, Grants]:
    """The authorisation table of a fleet, by certificate common name (docs/security.md)."""
    ns = keys.ns
    g: dict[str, Grants] = {}
    for rid in cfg.robot_ids:
        g[f"agent-{rid}"] = Grants(
            publish=(keys.out(rid), keys.cmd(rid), keys.status(f"agent-{rid}")),
            read=(keys.mocap, keys.out("*")),
            token=keys.alive("agent", rid))
        g[f"bridge-{rid}"] = Grants(
            publish=(keys.truth(rid), keys.status(f"bridge-{rid}"), keys.estop_ack(rid)),
            read=(keys.out(rid), keys.cmd(rid), keys.estop, keys.mocap),
            token=keys.alive("bridge", rid))
        g[f"vcreate-{rid}"] = Grants(
            publish=(keys.truth(rid), keys.status(f"vcreate-{rid}")), read=(),
            token=keys.alive("vcreate", rid))
    g["mocap"] = Grants(publish=(keys.mocap, keys.status("mocap")),
                        read=(f"{ns}/sim/truth/*",), token=keys.alive("mocap", "0"))
    g["emulator"] = Grants(publish=(keys.status("emulator"),),
                           read=(f"{ns}/sim/truth/*", keys.status("mocap")))
    g["recorder"] = Grants(publish=(keys.status("recorder"),), read=(keys.all,),
                           token=keys.alive("recorder", "0"))
    g["operator"] = Grants(publish=(keys.estop,), read=(keys.all,))
    return g


LIVELINESS_MSGS = ["declare_liveliness_subscriber", "liveliness_query", "reply"]
ADV = "@adv/**"  # zenoh-ext advanced publishers' cache, heartbeat and liveliness (agent.streams)
RECOVERING = ("recorder",)  # identities that subscribe with miss recovery (the recorder)


def acl_rules(cfg: ExperimentConfig, keys: wire.KeySpace) -> dict[str, Any]:
    """The Zenoh `access_control` section for every process (and the router) of a fleet.

    Per identity X (subject: cert_common_names [X]): ingress put/delete on X's publish keys
    (X may publish them), egress put/delete on X's read keys (data goes to X only where X may
    read) and ingress declare_subscriber on them (X may subscribe there), ingress
    liveliness_token on X's own token. Every fleet identity may send declarations (egress),
    watch the fleet's liveliness, and the router, which enforces the same rules, is trusted
    to forward. Everything else, the admin space `@/**` included, is denied.
    """
    ns = keys.ns
    table = grants(cfg, keys)
    fleet_ids = [*table, "router"]
    rules: list[dict[str, Any]] = [
        {"id": "declare-out", "permission": "allow", "flows": ["egress"],
         "messages": ["declare_subscriber", "declare_liveliness_subscriber",
                      "liveliness_token", "liveliness_query", "reply"],
         "key_exprs": [keys.all]},
        {"id": "liveliness-in", "permission": "allow", "flows": ["ingress"],
         "messages": LIVELINESS_MSGS, "key_exprs": [f"{ns}/alive/**"]},
        {"id": "router-all", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": ["put", "delete", "declare_subscriber", "liveliness_token",
                      "declare_queryable", "query", *LIVELINESS_MSGS],
         "key_exprs": [keys.all]},
        # The recorder's miss recovery (agent/net/streams.py): publishers announce their cache
        # (queryable, liveliness, heartbeat puts) under <key>/@adv/**, the recorder queries it.
        {"id": "adv-out", "permission": "allow", "flows": ["egress"],
         "messages": ["declare_queryable", "query", "reply", "put", "liveliness_token",
                      "declare_liveliness_subscriber", "liveliness_query"],
         "key_exprs": [f"{ns}/**/{ADV}"]},
        {"id": "adv-recover", "permission": "allow", "flows": ["ingress"],
         "messages": ["query", "declare_liveliness_subscriber", "liveliness_query",
                      "declare_subscriber", "liveliness_token"],
         "key_exprs": [f"{ns}/**/{ADV}"]},
    ]
    subjects = [{"id": cn, "cert_common_names": [cn]} for cn in fleet_ids]
    policies: list[dict[str, Any]] = [
        {"id": "fleet-declare", "rules": ["declare-out", "liveliness-in", "adv-out"],
         "subjects": fleet_ids},
        {"id": "recovering", "rules": ["adv-recover"],
         "subjects": [cn for cn in RECOVERING if cn in table]},
        {"id": "router", "rules": ["router-all"], "subjects": ["router"]},
    ]
    for cn, gr in table.items():
        own: list[str] = []
        if gr.publish:
            # a cache reply carries the sample's own key: X may answer recovery on its keys
            rules.append({"id": f"{cn}-publish", "permission": "allow", "flows": ["ingress"],
                          "messages": ["put", "delete", "reply"],
                          "key_exprs": list(gr.publish)})
            # ...and the recovery side of the same streams: cache, heartbeat, announcement
            rules.append({"id": f"{cn}-publish-adv", "permission": "allow",
                          "flows": ["ingress"],
                          "messages": ["put", "reply", "declare_queryable", "liveliness_token"],
                          "key_exprs": [f"{k}/{ADV}" for k in gr.publish]})
            own += [f"{cn}-publish", f"{cn}-publish-adv"]
        if gr.read:
            rules.append({"id": f"{cn}-read", "permission": "allow", "flows": ["egress"],
                          "messages": ["put", "delete"], "key_exprs": list(gr.read)})
            rules.append({"id": f"{cn}-subscribe", "permission": "allow",
                          "flows": ["ingress"], "messages": ["declare_subscriber"],
                          "key_exprs": list(gr.read)})
            own += [f"{cn}-read", f"{cn}-subscribe"]
        if gr.token:
            rules.append({"id": f"{cn}-token", "permission": "allow", "flows": ["ingress"],
                          "messages": ["liveliness_token"], "key_exprs": [gr.token]})
            own.append(f"{cn}-token")
        if own:
            policies.append({"id": f"{cn}-policy", "rules": own, "subjects": [cn]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def session_security(cfg: ExperimentConfig, config_path: str | Path | None, cn: str,
                     keys: wire.KeySpace) -> tuple[Identity, dict[str, Any]] | None:
    """What `transport.zenoh_config(security=...)` needs for identity `cn`, or None when the
    config has no credentials (security off). Raises SecurityError before any session opens."""
    d = credentials_dir(cfg, config_path)
    if d is None:
        return None
    return load_identity(d, cn), acl_rules(cfg, keys)


def tls_config(ident: Identity) -> dict[str, Any]:
    """`transport.link.tls` for one identity: mutual authentication under the fleet CA."""
    return {"root_ca_certificate": str(ident.ca),
            "listen_private_key": str(ident.key), "listen_certificate": str(ident.cert),
            "connect_private_key": str(ident.key), "connect_certificate": str(ident.cert),
            "enable_mtls": True,
            # peers connect to addresses of many hosts: the identity is the common name under
            # the fleet CA (checked by the ACL), not a host name
            "verify_name_on_connect": False}


def check_endpoints(endpoints: Iterable[str]) -> None:
    """With security on every endpoint must be TLS (a tcp/ one would bypass authentication)."""
    plain = [e for e in endpoints if not e.startswith("tls/")]
    if plain:
        raise SecurityError(f"security is on: endpoint(s) {', '.join(plain)} must be tls/… "
                            "(e.g. tls/192.168.1.10:7447)")
