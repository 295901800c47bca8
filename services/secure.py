"""A run's Zenoh security: a CA and TLS certificates, passwords, and the router's access control.

:func:`write_secrets` writes a new set of files (directories mode 0700, every
file 0600). The identities are the router and the roles :data:`ROLES`
(learner, actor, dashboard)::

    ca.pem                     the run's CA certificate (every party trusts only it)
    router.pem, router.key     the router's TLS certificate (signed by the CA) and key
    <role>.pem, <role>.key     each role's client certificate (common name: the role) and key
    users.txt                  the router's user:password dictionary, one line per identity
    <identity>.credentials     each identity's own "user:password" line
    router.json5               the router's Zenoh config: TLS listener, mTLS, usrpwd, ACL
    <role>.json5               a client's Zenoh config: TLS trusting ``ca.pem``, its certificate
    router-client.json5        the same for the router's own healthcheck, with its certificate

either all in one directory (``bpp launch --secure``: every process runs as one
user on one host), or with ``per_role`` one subdirectory per identity
(``router/``, ``learner/``, ``actor/``, ``dashboard/``) holding only that
identity's files and ``ca.pem`` (:func:`identity_files`), for containers: each
gets its own directory and cannot read another role's key or password. The
CA's own key is not kept: nothing signs after the files are made, so a leaked
directory cannot mint more certificates. Every certificate is valid from five
minutes before it is made for ``lifetime`` (default 30 days); after that no
session can open with it, and :mod:`services.certificates` says so when one
fails. :func:`renewal_reason` tells whether a set on disk needs replacing.

A service of role ``r`` connects to the router's ``tls/HOST:PORT`` endpoint
with ``transport.zenoh_config = r.json5`` and ``transport.credentials_file =
r.credentials``: :func:`services.transport.zenoh_config` reads the user and
password into the session's config, so no config file holds a password. The
router refuses a client without a certificate of the run's CA (mutual TLS),
without credentials, or with a wrong password. The router's own identity
(``router-client.json5``, ``router.credentials``) only logs in, for ``bpp
health --role router``: no rule names it, so the access control denies it
everything.

**Access control** (:func:`access_control`) runs in the router with
``default_permission: "deny"``; each role's subject is its username and its
certificate's common name. Zenoh
checks a message twice: *ingress* as it enters the router from a client, and
*egress* as the router delivers it to a client, against that client's own
subject. So a role that subscribes to a key needs ``put`` on it allowed in the
egress flow (what it may receive), one that answers queries needs ``query``
in egress, and one that publishes needs to hear of its subscribers
(``declare_subscriber`` in egress, for any key of the run: a subscription to
``metrics/*`` is not within a rule for ``metrics/learner``); without that a
Zenoh client stops sending after its first put, as it believes nobody listens.
What each role may do (``<run>`` is the run id, ``*`` for any run) is
:data:`ROLE_RULES`:

=========  ====================================================================
learner    put weights, ``acks/*`` (one per actor), ``metrics/learner``, ``probe/learner``;
           answer queries on ``weights/latest``; subscribe to transitions,
           episodes, eval, and its own ``metrics/learner`` (its healthcheck)
actor      put transitions, episodes, eval, ``metrics/actor*``; subscribe to
           weights and acks; query ``weights/latest``
dashboard  subscribe to everything of the run, query ``weights/latest``; put nothing
=========  ====================================================================

Each role also holds a liveliness token under ``alive/<role>/`` and may watch
``alive/**`` (subscribe and query): an actor must see the learner come and go, since
without a learner it drops and counts its batches (``dropped/no_learner``).

A subject is a username *and* a certificate common name, so a role needs both
its password and its certificate. A role's message outside its rules is
dropped by the router: an actor's forged weights never reach the other actors.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import json
import os
import re
import secrets
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "DEFAULT_LIFETIME",
    "IDENTITIES",
    "ROLES",
    "ROLE_RULES",
    "SecureFiles",
    "access_control",
    "client_config",
    "identity_files",
    "main",
    "parse_duration",
    "renewal_reason",
    "router_config",
    "write_configs",
    "write_secrets",
]

#: The roles that hold credentials; each is a Zenoh username and an ACL subject.
ROLES = ("learner", "actor", "dashboard")
#: Everyone with a certificate and a password: the router (which logs in only for its own
#: healthcheck, and may do nothing else) and the roles.
IDENTITIES = ("router", *ROLES)
#: How long certificates are valid unless told otherwise.
DEFAULT_LIFETIME = datetime.timedelta(days=30)

#: Per role, per ACL message kind, ``(ingress keys, egress keys)`` below ``bpp/<run>/``.
#: Ingress: what the role may send into the router; egress: what the router may deliver to it.
ROLE_RULES: dict[str, dict[str, tuple[tuple[str, ...], tuple[str, ...]]]] = {
    "learner": {
        "put": (("weights", "acks/*", "metrics/learner", "probe/learner"),
                ("transitions/*", "episodes/*", "eval/*", "metrics/learner")),
        "declare_subscriber": (("transitions/*", "episodes/*", "eval/*", "metrics/learner"),
                               ("**",)),
        "declare_queryable": (("weights/latest",), ()),
        "query": ((), ("weights/latest",)),
        "reply": (("weights/latest",), ()),
        "liveliness_token": (("alive/learner/*",), ("alive/**",)),
        "declare_liveliness_subscriber": (("alive/**",), ()),
        "liveliness_query": (("alive/**",), ()),
    },
    "actor": {
        "put": (("transitions/*", "episodes/*", "eval/*", "metrics/actor$*"),
                ("weights", "acks/*")),
        "declare_subscriber": (("weights", "acks/*"), ("**",)),
        "declare_queryable": ((), ("weights/latest",)),
        "query": (("weights/latest",), ()),
        "reply": ((), ("weights/latest",)),
        "liveliness_token": (("alive/actor/*",), ("alive/**",)),
        "declare_liveliness_subscriber": (("alive/**",), ()),
        "liveliness_query": (("alive/**",), ()),
    },
    "dashboard": {
        "put": ((), ("**",)),
        "declare_subscriber": (("**",), ()),
        "declare_queryable": ((), ("weights/latest",)),
        "query": (("weights/latest",), ()),
        "reply": ((), ("weights/latest",)),
        "liveliness_token": (("alive/dashboard/*",), ("alive/**",)),
        "declare_liveliness_subscriber": (("alive/**",), ()),
        "liveliness_query": (("alive/**",), ()),
    },
}  # fmt: skip

_FILE_MODE = 0o600
_DIR_MODE = 0o700
#: Valid from this long before they are made: the clocks of a run's hosts need not agree.
_CLOCK_SLACK = datetime.timedelta(minutes=5)
_UNITS = {"d": 86400, "h": 3600, "m": 60, "s": 1}


def parse_duration(text: str) -> datetime.timedelta:
    """``"30d"``, ``"12h"``, ``"90m"``, ``"45s"`` (or a bare number of days) as a timedelta;
    ValueError unless it is positive."""
    match = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*([dhms]?)\s*", text)
    if match is None:
        raise ValueError(f"a lifetime looks like 30d, 12h, 90m or 45s, got {text!r}")
    seconds = float(match.group(1)) * _UNITS[match.group(2) or "d"]
    if seconds <= 0:
        raise ValueError(f"a certificate lifetime must be positive, got {text!r}")
    return datetime.timedelta(seconds=seconds)


def access_control(run_id: str = "*") -> dict[str, Any]:
    """The router's ``access_control`` section for run ``run_id`` (``*``: any run)."""
    rules, policies = [], []
    for role, messages in ROLE_RULES.items():
        ids = []
        for message, flows in messages.items():
            for flow, keys in zip(("ingress", "egress"), flows, strict=True):
                if not keys:
                    continue
                rule_id = f"{role}-{message}-{flow}"
                rules.append(
                    {
                        "id": rule_id,
                        "messages": [message],
                        "flows": [flow],
                        "permission": "allow",
                        "key_exprs": [f"bpp/{run_id}/{key}" for key in keys],
                    }
                )
                ids.append(rule_id)
        policies.append({"rules": ids, "subjects": [role]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [
            {"id": role, "usernames": [role], "cert_common_names": [role]} for role in ROLE_RULES
        ],
        "policies": policies,
    }


def router_config(directory: Path | str, run_id: str = "*") -> dict[str, Any]:
    """The router's Zenoh config, with the TLS and dictionary files in ``directory``."""
    d = Path(directory)
    return {
        "transport": {
            "link": {
                "tls": {
                    "root_ca_certificate": str(d / "ca.pem"),
                    "listen_certificate": str(d / "router.pem"),
                    "listen_private_key": str(d / "router.key"),
                    "enable_mtls": True,
                }
            },
            "auth": {"usrpwd": {"dictionary_file": str(d / "users.txt")}},
        },
        "access_control": access_control(run_id),
    }


def client_config(identity: str, directory: Path | str) -> dict[str, Any]:
    """The Zenoh config of a client ``identity`` (a role, or ``router`` for its healthcheck):
    TLS that trusts only ``directory/ca.pem``, with the identity's certificate (credentials
    come from ``transport.credentials_file``)."""
    _check_identity(identity)
    d = Path(directory)
    tls = {
        "root_ca_certificate": str(d / "ca.pem"),
        "connect_certificate": str(d / f"{identity}.pem"),
        "connect_private_key": str(d / f"{identity}.key"),
        "enable_mtls": True,
    }
    return {"transport": {"link": {"tls": tls}}}


def _check_identity(identity: str) -> None:
    if identity not in IDENTITIES:
        raise ValueError(f"unknown role {identity!r}; roles: {', '.join(IDENTITIES)}")


def _client_config_name(identity: str) -> str:
    return "router-client.json5" if identity == "router" else f"{identity}.json5"


def identity_files(identity: str) -> tuple[str, ...]:
    """The files ``identity`` needs, and in a per-role set holds: ``ca.pem``, its certificate,
    key, credentials and Zenoh client config; the router also its dictionary and its own
    config."""
    _check_identity(identity)
    own = ("ca.pem", f"{identity}.pem", f"{identity}.key", f"{identity}.credentials")
    if identity == "router":
        return (*own, "users.txt", "router.json5", "router-client.json5")
    return (*own, f"{identity}.json5")


@dataclass(frozen=True)
class SecureFiles:
    """The files :func:`write_secrets` made (see the module docstring): in ``directory``, or
    with ``per_role`` in ``directory/<identity>/``."""

    directory: Path
    per_role: bool = False

    def identity_directory(self, identity: str) -> Path:
        """Where ``identity``'s files are."""
        _check_identity(identity)
        return self.directory / identity if self.per_role else self.directory

    def _path(self, identity: str, name: str) -> Path:
        return self.identity_directory(identity) / name

    @property
    def ca(self) -> Path:
        return self._path("router", "ca.pem")

    @property
    def router_config(self) -> Path:
        return self._path("router", "router.json5")

    def certificate(self, identity: str) -> Path:
        """``identity``'s TLS certificate (PEM)."""
        return self._path(identity, f"{identity}.pem")

    def client_config(self, identity: str) -> Path:
        """The Zenoh config file of an ``identity`` client."""
        return self._path(identity, _client_config_name(identity))

    def credentials_file(self, identity: str) -> Path:
        """The file holding ``identity``'s ``user:password`` line."""
        return self._path(identity, f"{identity}.credentials")

    def paths(self) -> list[Path]:
        """Every file of the set."""
        names = {(i, n) for i in IDENTITIES for n in identity_files(i)}
        return sorted({self._path(i, n) for i, n in names})


def _write(path: Path, data: bytes, mode: int = _FILE_MODE) -> None:
    """Write ``data`` to a new file of ``mode`` (0600: never readable by others, not even
    briefly)."""
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _certificates(
    hosts: Sequence[str], lifetime: datetime.timedelta
) -> dict[str, tuple[bytes, bytes | None]]:
    """PEM ``{name: (certificate, key)}``: the CA (no key kept), the router for ``hosts``, and
    one client certificate per role (common name: the role)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = datetime.datetime.now(datetime.UTC)
    start, end = now - _CLOCK_SLACK, now + lifetime
    pem = serialization.Encoding.PEM
    signs_certificates = x509.KeyUsage(
        digital_signature=True, content_commitment=False, key_encipherment=False,
        data_encipherment=False, key_agreement=False, key_cert_sign=True, crl_sign=True,
        encipher_only=False, decipher_only=False,
    )  # fmt: skip
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "bpp run CA")])
    ca = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(signs_certificates, critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    out: dict[str, tuple[bytes, bytes | None]] = {"ca": (ca.public_bytes(pem), None)}

    def leaf(name: str, usages: list[x509.ObjectIdentifier], sans: list[x509.GeneralName]) -> None:
        key = ec.generate_private_key(ec.SECP256R1())
        builder = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
            .issuer_name(ca_name)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start)
            .not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
        )
        if sans:
            builder = builder.add_extension(x509.SubjectAlternativeName(sans), critical=False)
        key_pem = key.private_bytes(
            pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )
        out[name] = (builder.sign(ca_key, hashes.SHA256()).public_bytes(pem), key_pem)

    names: list[x509.GeneralName] = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    # The router's certificate also authenticates it as a client, for its own healthcheck.
    leaf("router", [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH], names)
    for role in ROLES:
        leaf(role, [ExtendedKeyUsageOID.CLIENT_AUTH], [])
    return out


def _make_directory(path: Path) -> None:
    path.mkdir(mode=_DIR_MODE, parents=True, exist_ok=True)
    path.chmod(_DIR_MODE)


def write_secrets(
    directory: Path | str,
    run_id: str = "*",
    hosts: Sequence[str] = ("localhost", "127.0.0.1"),
    lifetime: datetime.timedelta = DEFAULT_LIFETIME,
    config_directory: Path | str | None = None,
    per_role: bool = False,
) -> SecureFiles:
    """Make a new CA, the router's certificate for ``hosts``, a password per identity, and the
    Zenoh configs of :func:`router_config` and :func:`client_config`, in ``directory`` (with
    ``per_role``, in ``directory/<identity>/``, each holding :func:`identity_files`).

    Every certificate is valid for ``lifetime`` from now. Every file is new (earlier ones
    are replaced) and has mode 0600; the directories are made with mode 0700. The configs
    name the files by ``config_directory`` (default the directory holding them): where a
    container mounts them, e.g. ``/run/secrets/bpp``.
    """
    if not hosts:
        raise ValueError("the router's certificate needs at least one host name or address")
    if lifetime <= datetime.timedelta(0):
        raise ValueError(f"a certificate lifetime must be positive, got {lifetime}")
    files = SecureFiles(Path(directory), per_role)
    _make_directory(files.directory)
    contents: dict[str, bytes] = {}
    for name, (cert, key) in _certificates(hosts, lifetime).items():
        contents[f"{name}.pem"] = cert
        if key is not None:
            contents[f"{name}.key"] = key
    lines = {who: f"{who}:{secrets.token_urlsafe(24)}\n" for who in IDENTITIES}
    contents["users.txt"] = "".join(lines.values()).encode()
    for who, line in lines.items():
        contents[f"{who}.credentials"] = line.encode()
    for identity in IDENTITIES:
        where = files.identity_directory(identity)
        _make_directory(where)
        configs = _configs(config_directory or where, run_id)
        for name in identity_files(identity):
            if name.endswith(".json5"):
                _write(where / name, configs[name])
            else:
                _write(where / name, contents[name])
    return files


def _configs(where: Path | str, run_id: str) -> dict[str, bytes]:
    """The text of ``router.json5`` and each client config, naming the files in ``where``."""
    configs = {"router.json5": router_config(where, run_id)}
    configs.update({_client_config_name(i): client_config(i, where) for i in IDENTITIES})
    out = {}
    for name, content in configs.items():
        what = name.removesuffix(".json5").replace("-client", " as a client (its healthcheck)")
        comment = (
            f"// The Zenoh config of bpp's {what}, made by services/secure.py (docs/security.md)"
        )
        out[name] = f"{comment}\n{json.dumps(content, indent=2)}\n".encode()
    return out


def write_configs(
    directory: Path | str,
    run_id: str = "*",
    config_directory: Path | str | None = None,
    mode: int = 0o644,
) -> None:
    """Write ``router.json5``, ``router-client.json5`` and ``<role>.json5`` (no secrets in
    them) into ``directory``, naming the certificates and the dictionary by
    ``config_directory`` (default ``directory``)."""
    d = Path(directory)
    for name, text in _configs(d if config_directory is None else config_directory, run_id).items():
        _write(d / name, text, mode)


def renewal_reason(
    files: SecureFiles, within: datetime.timedelta, now: datetime.datetime | None = None
) -> str | None:
    """Why the set ``files`` must be made anew: a file is missing, or a certificate is not
    valid for ``within`` more; None if it can stay."""
    from services.certificates import read_certificates, utc_text

    now = now or datetime.datetime.now(datetime.UTC)
    missing = [p for p in files.paths() if not p.is_file()]
    if missing:
        return f"{len(missing)} of its files are missing ({missing[0]}, ...)"
    certificates = [files.ca, *(files.certificate(i) for i in IDENTITIES)]
    for path in certificates:
        read = read_certificates(path, str(path))
        if not read:
            return f"{path} holds no certificate"
        for cert in read:
            if cert.not_before > now:
                return f"{path} is not valid before {utc_text(cert.not_before)}"
            if cert.not_after - now < within:
                return f"{path} expires at {utc_text(cert.not_after)}"
    return None


def _valid_until(files: SecureFiles) -> str:
    """When the first certificate of ``files`` expires, as text."""
    from services.certificates import read_certificates, utc_text

    paths = [files.ca, *(files.certificate(i) for i in IDENTITIES)]
    return utc_text(min(c.not_after for p in paths for c in read_certificates(p, str(p))))


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m services.secure DIR``: write a run's secrets (see :func:`write_secrets`)."""
    parser = argparse.ArgumentParser(
        prog="python -m services.secure",
        description="Make a CA, the router's TLS certificate, passwords and Zenoh configs "
        "(TLS, user/password authentication, access control) for a run.",
    )
    parser.add_argument("directory", type=Path, help="where to write them (made mode 0700)")
    parser.add_argument("--run-id", default="*", help="the run the ACL admits (default: any)")
    parser.add_argument(
        "--host",
        dest="hosts",
        action="append",
        default=[],
        help="a name or address clients reach the router by (repeatable; default localhost "
        "and 127.0.0.1)",
    )
    parser.add_argument(
        "--lifetime",
        default="30d",
        help="how long the certificates are valid: 30d, 12h, 90m or 45s (default 30d)",
    )
    parser.add_argument(
        "--per-role",
        action="store_true",
        help="one subdirectory per identity (router, learner, actor, dashboard) holding only "
        "its own files, for one container or Secret each",
    )
    parser.add_argument(
        "--renew-before",
        default=None,
        metavar="LIFETIME",
        help="keep a complete set already in the directory whose certificates are all valid "
        "for longer than this (e.g. 7d); else make a new one. Default: always a new one",
    )
    parser.add_argument(
        "--configs-only",
        action="store_true",
        help="write only the Zenoh configs (no secrets in them; mode 0644), e.g. the ones in "
        "deploy/zenoh",
    )
    parser.add_argument(
        "--mount",
        default=None,
        help="the path where the services read their files (e.g. /run/secrets/bpp in a "
        "container); default the directory that holds them",
    )
    args = parser.parse_args(argv)
    if args.configs_only:
        args.directory.mkdir(parents=True, exist_ok=True)
        write_configs(args.directory, args.run_id, args.mount)
        print(f"wrote the Zenoh configs to {args.directory}")
        return 0
    try:
        lifetime = parse_duration(args.lifetime)
        renew = None if args.renew_before is None else parse_duration(args.renew_before)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    existing = SecureFiles(args.directory, args.per_role)
    if renew is not None:
        reason = renewal_reason(existing, renew)
        if reason is None:
            print(f"kept the secrets in {args.directory}, valid until {_valid_until(existing)}")
            return 0
        print(f"making new secrets in {args.directory}: {reason}")
    try:
        files = write_secrets(
            args.directory,
            args.run_id,
            args.hosts or ("localhost", "127.0.0.1"),
            lifetime,
            args.mount,
            per_role=args.per_role,
        )
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(
        f"wrote the CA, router certificate, passwords and Zenoh configs to {files.directory}, "
        f"valid until {_valid_until(files)}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
