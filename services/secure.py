"""A run's Zenoh security: a CA and TLS certificates, passwords, and the router's access control.

:func:`write_secrets` writes, into one directory (mode 0700, every file 0600)::

    ca.pem                     the run's CA certificate (every party trusts only it)
    router.pem, router.key     the router's TLS certificate (signed by the CA) and key
    <role>.pem, <role>.key     each role's client certificate (common name: the role) and key
    users.txt                  the router's user:password dictionary, one line per role
    <role>.credentials         each role's own "user:password" line
    router.json5               the router's Zenoh config: TLS listener, mTLS, usrpwd, ACL
    <role>.json5               a client's Zenoh config: TLS trusting ``ca.pem``, its certificate

for the roles :data:`ROLES` (learner, actor, dashboard). The CA's own key is
not kept: nothing signs after the files are made, so a leaked directory cannot
mint more certificates.

A service of role ``r`` connects to the router's ``tls/HOST:PORT`` endpoint
with ``transport.zenoh_config = r.json5`` and ``transport.credentials_file =
r.credentials``: :func:`services.transport.zenoh_config` reads the user and
password into the session's config, so no config file holds a password. The
router refuses a client without a certificate of the run's CA (mutual TLS),
without credentials, or with a wrong password.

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
learner    put weights, ``acks/learner``, ``metrics/learner``, ``probe/learner``;
           answer queries on ``weights/latest``; subscribe to transitions,
           episodes, eval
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
import secrets
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "ROLES",
    "ROLE_RULES",
    "SecureFiles",
    "access_control",
    "client_config",
    "main",
    "router_config",
    "write_configs",
    "write_secrets",
]

#: The roles that hold credentials; each is a Zenoh username and an ACL subject.
ROLES = ("learner", "actor", "dashboard")

#: Per role, per ACL message kind, ``(ingress keys, egress keys)`` below ``bpp/<run>/``.
#: Ingress: what the role may send into the router; egress: what the router may deliver to it.
ROLE_RULES: dict[str, dict[str, tuple[tuple[str, ...], tuple[str, ...]]]] = {
    "learner": {
        "put": (("weights", "acks/learner", "metrics/learner", "probe/learner"),
                ("transitions/*", "episodes/*", "eval/*")),
        "declare_subscriber": (("transitions/*", "episodes/*", "eval/*"), ("**",)),
        "declare_queryable": (("weights/latest",), ()),
        "query": ((), ("weights/latest",)),
        "reply": (("weights/latest",), ()),
        "liveliness_token": (("alive/learner/*",), ("alive/**",)),
        "declare_liveliness_subscriber": (("alive/**",), ()),
        "liveliness_query": (("alive/**",), ()),
    },
    "actor": {
        "put": (("transitions/*", "episodes/*", "eval/*", "metrics/actor$*"),
                ("weights", "acks/learner")),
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


def client_config(role: str, directory: Path | str) -> dict[str, Any]:
    """The Zenoh config of a ``role`` client: TLS that trusts only ``directory/ca.pem``, with
    the role's certificate (credentials come from ``transport.credentials_file``)."""
    _check_role(role)
    d = Path(directory)
    tls = {
        "root_ca_certificate": str(d / "ca.pem"),
        "connect_certificate": str(d / f"{role}.pem"),
        "connect_private_key": str(d / f"{role}.key"),
        "enable_mtls": True,
    }
    return {"transport": {"link": {"tls": tls}}}


def _check_role(role: str) -> None:
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}; roles: {', '.join(ROLES)}")


@dataclass(frozen=True)
class SecureFiles:
    """The files :func:`write_secrets` made (see the module docstring)."""

    directory: Path

    @property
    def ca(self) -> Path:
        return self.directory / "ca.pem"

    @property
    def router_config(self) -> Path:
        return self.directory / "router.json5"

    def client_config(self, role: str) -> Path:
        """The Zenoh config file of a ``role`` client."""
        _check_role(role)
        return self.directory / f"{role}.json5"

    def credentials_file(self, role: str) -> Path:
        """The file holding ``role``'s ``user:password`` line."""
        _check_role(role)
        return self.directory / f"{role}.credentials"


def _write(path: Path, data: bytes, mode: int = _FILE_MODE) -> None:
    """Write ``data`` to a new file of ``mode`` (0600: never readable by others, not even
    briefly)."""
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _certificates(hosts: Sequence[str], days: int) -> dict[str, tuple[bytes, bytes | None]]:
    """PEM ``{name: (certificate, key)}``: the CA (no key kept), the router for ``hosts``, and
    one client certificate per role (common name: the role)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = datetime.datetime.now(datetime.UTC)
    # A few minutes back: clocks of the hosts in a run need not agree to the second.
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=days)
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

    def leaf(name: str, usage: x509.ObjectIdentifier, sans: list[x509.GeneralName]) -> None:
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
            .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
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
    leaf("router", ExtendedKeyUsageOID.SERVER_AUTH, names)
    for role in ROLES:
        leaf(role, ExtendedKeyUsageOID.CLIENT_AUTH, [])
    return out


def write_secrets(
    directory: Path | str,
    run_id: str = "*",
    hosts: Sequence[str] = ("localhost", "127.0.0.1"),
    days: int = 30,
    config_directory: Path | str | None = None,
) -> SecureFiles:
    """Make a new CA, the router's certificate for ``hosts``, a password per role, and the
    Zenoh configs of :func:`router_config` and :func:`client_config`, in ``directory``.

    Every file is new (earlier ones are replaced) and has mode 0600; ``directory``
    is made with mode 0700. The configs name the files by ``config_directory``
    (default ``directory``): where a container mounts them, e.g. ``/run/secrets/bpp``.
    """
    if not hosts:
        raise ValueError("the router's certificate needs at least one host name or address")
    if days < 1:
        raise ValueError(f"certificates must be valid for at least 1 day, got {days}")
    d = Path(directory)
    d.mkdir(mode=_DIR_MODE, parents=True, exist_ok=True)
    d.chmod(_DIR_MODE)
    for name, (cert, key) in _certificates(hosts, days).items():
        _write(d / f"{name}.pem", cert)
        if key is not None:
            _write(d / f"{name}.key", key)
    lines = {role: f"{role}:{secrets.token_urlsafe(24)}\n" for role in ROLES}
    _write(d / "users.txt", "".join(lines.values()).encode())
    for role, line in lines.items():
        _write(d / f"{role}.credentials", line.encode())
    write_configs(d, run_id, config_directory, mode=_FILE_MODE)
    return SecureFiles(d)


def write_configs(
    directory: Path | str,
    run_id: str = "*",
    config_directory: Path | str | None = None,
    mode: int = 0o644,
) -> None:
    """Write ``router.json5`` and ``<role>.json5`` (no secrets in them) into ``directory``,
    naming the certificates and the dictionary by ``config_directory`` (default ``directory``)."""
    d = Path(directory)
    where = d if config_directory is None else Path(config_directory)
    configs = {"router": router_config(where, run_id)}
    configs.update({role: client_config(role, where) for role in ROLES})
    for name, content in configs.items():
        comment = (
            f"// The Zenoh config of bpp's {name}, made by services/secure.py (docs/security.md)"
        )
        text = f"{comment}\n{json.dumps(content, indent=2)}\n"
        _write(d / f"{name}.json5", text.encode(), mode)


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
    parser.add_argument("--days", type=int, default=30, help="certificate lifetime (default 30)")
    parser.add_argument(
        "--configs-only",
        action="store_true",
        help="write only the Zenoh configs (no secrets in them; mode 0644), e.g. the ones in "
        "deploy/zenoh",
    )
    parser.add_argument(
        "--mount",
        default=None,
        help="the directory's path where the services read it (e.g. /run/secrets/bpp in a "
        "container); default the directory itself",
    )
    args = parser.parse_args(argv)
    if args.configs_only:
        args.directory.mkdir(parents=True, exist_ok=True)
        write_configs(args.directory, args.run_id, args.mount)
        print(f"wrote the Zenoh configs to {args.directory}")
        return 0
    try:
        files = write_secrets(
            args.directory,
            args.run_id,
            args.hosts or ("localhost", "127.0.0.1"),
            args.days,
            args.mount,
        )
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"wrote the CA, router certificate, passwords and Zenoh configs to {files.directory}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
