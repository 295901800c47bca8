"""Whether the TLS certificates on a Zenoh client's way to its router are within their dates.

A session that cannot open because a certificate has expired looks, to Zenoh,
like a router that is not there: ``zenoh.open`` fails with the same error. So
when a session does not open, :func:`certificate_error` looks at the
certificates involved and says which one is out of date, and since when:

- the files the client's Zenoh config names (``transport.zenoh_config``):
  the CA it trusts (``root_ca_certificate``) and its own certificate
  (``connect_certificate``);
- the certificate each ``tls/HOST:PORT`` router endpoint presents, read with a
  TLS handshake that trusts nothing (:func:`router_certificate`), bounded by
  ``timeout_s``.

Certificates are compared with this host's clock; one whose ``notBefore`` is
still ahead counts too ("not yet valid": a clock that is wrong, or files made
on a host whose clock runs ahead).
"""

from __future__ import annotations

import contextlib
import datetime
import json
import socket
import ssl
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from services.config import TransportConfig

__all__ = [
    "Certificate",
    "CertificateError",
    "certificate_error",
    "client_certificates",
    "describe_problems",
    "read_certificates",
    "router_certificate",
    "utc_text",
]


class CertificateError(ConnectionError):
    """A Zenoh session cannot open because a certificate it needs is outside its dates."""


@dataclass(frozen=True)
class Certificate:
    """One certificate: what it is to this client (``label``), its subject's common name and
    its validity period (UTC)."""

    label: str
    common_name: str
    not_before: datetime.datetime
    not_after: datetime.datetime

    def problem(self, now: datetime.datetime) -> str | None:
        """``"expired"`` or ``"not yet valid"`` at ``now``, or None while it is valid."""
        if now > self.not_after:
            return "expired"
        if now < self.not_before:
            return "not yet valid"
        return None

    def describe(self, now: datetime.datetime) -> str:
        """One line naming the certificate and its date, e.g. ``the client certificate
        /run/secrets/bpp/actor.pem (actor) expired at 2026-01-01 00:00:00 UTC``."""
        name = f"{self.label} ({self.common_name})"
        if now > self.not_after:
            return f"{name} expired at {utc_text(self.not_after)}"
        if now < self.not_before:
            return f"{name} is not valid before {utc_text(self.not_before)}"
        return f"{name} is valid until {utc_text(self.not_after)}"


def utc_text(moment: datetime.datetime) -> str:
    """``moment`` as ``2026-01-01 00:00:00 UTC``."""
    return moment.astimezone(datetime.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


def _common_name(cert: Any) -> str:
    from cryptography.x509.oid import NameOID

    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(names[0].value) if names else cert.subject.rfc4514_string()


def _record(cert: Any, label: str) -> Certificate:
    return Certificate(
        label, _common_name(cert), cert.not_valid_before_utc, cert.not_valid_after_utc
    )


def read_certificates(path: Path, label: str) -> list[Certificate]:
    """Every certificate of the PEM file ``path`` (a chain may hold several), labelled
    ``label``; empty if the file cannot be read or holds none."""
    from cryptography import x509

    try:
        return [_record(c, label) for c in x509.load_pem_x509_certificates(path.read_bytes())]
    except (OSError, ValueError):
        return []


def _tls_settings(zenoh_config: Path | None) -> dict[str, Any]:
    """``transport/link/tls`` of a Zenoh config file, as Zenoh itself reads it (JSON5)."""
    if zenoh_config is None or not zenoh_config.is_file():
        return {}
    import zenoh

    try:
        settings = json.loads(
            zenoh.Config.from_file(str(zenoh_config)).get_json("transport/link/tls")
        )
    except (zenoh.ZError, ValueError):
        return {}
    return settings if isinstance(settings, dict) else {}


def _tls_address(endpoint: str) -> tuple[str, int] | None:
    """``(host, port)`` of a ``tls/HOST:PORT`` endpoint (``tls/[::1]:7447``), else None."""
    proto, _, address = endpoint.partition("/")
    host, _, port = address.partition("#")[0].rpartition(":")
    if proto != "tls" or not host or not port.isdigit():
        return None
    return host.strip("[]"), int(port)


def router_certificate(
    endpoint: str,
    timeout_s: float,
    certificate: Path | None = None,
    key: Path | None = None,
) -> Certificate | None:
    """The certificate the router at ``endpoint`` (``tls/HOST:PORT``) presents, read with a
    handshake that verifies nothing (so that an expired one can be read), offering the client
    ``certificate`` and ``key`` when given (a router that asks for one); None if it cannot
    be had within ``timeout_s``."""
    from cryptography import x509

    address = _tls_address(endpoint)
    if address is None:
        return None
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    context.check_hostname = False
    context.verify_mode = ssl.CERT_NONE
    if certificate is not None and key is not None:
        # Without them (unreadable, expired) the router's certificate can still be read.
        with contextlib.suppress(OSError, ssl.SSLError):
            context.load_cert_chain(str(certificate), str(key))
    try:
        with (
            socket.create_connection(address, timeout=timeout_s) as raw,
            context.wrap_socket(raw, server_hostname=address[0]) as tls,
        ):
            der = tls.getpeercert(binary_form=True)
    except (OSError, ssl.SSLError, ValueError):
        return None
    if not der:
        return None
    return _record(x509.load_der_x509_certificate(der), f"the router's certificate at {endpoint}")


def client_certificates(
    config: TransportConfig, probe_router: bool = True, timeout_s: float = 1.0
) -> list[Certificate]:
    """The certificates a client of ``config`` uses: its CA and its own certificate (from
    ``config.zenoh_config``), and with ``probe_router`` the certificate of each ``tls/``
    router endpoint in ``config.connect`` (each handshake bounded by ``timeout_s``)."""
    tls = _tls_settings(config.zenoh_config)
    out: list[Certificate] = []
    ca, own = tls.get("root_ca_certificate"), tls.get("connect_certificate")
    if isinstance(ca, str):
        out += read_certificates(Path(ca), f"the CA certificate {ca}")
    if isinstance(own, str):
        out += read_certificates(Path(own), f"the client certificate {own}")
    if probe_router:
        key = tls.get("connect_private_key")
        for endpoint in config.connect:
            router = router_certificate(
                endpoint,
                timeout_s,
                Path(own) if isinstance(own, str) else None,
                Path(key) if isinstance(key, str) else None,
            )
            if router is not None:
                out.append(router)
    return out


def describe_problems(certificates: Sequence[Certificate], now: datetime.datetime) -> str | None:
    """``"certificate expired: <which> expired at <when>; ..."`` (or ``"certificate not yet
    valid: ..."``) for the certificates outside their dates at ``now``; None if none is."""
    bad = [c for c in certificates if c.problem(now) is not None]
    if not bad:
        return None
    kind = "expired" if any(c.problem(now) == "expired" for c in bad) else "not yet valid"
    return f"certificate {kind}: " + "; ".join(c.describe(now) for c in bad)


def certificate_error(
    config: TransportConfig, timeout_s: float = 1.0, now: datetime.datetime | None = None
) -> CertificateError | None:
    """Why a session of ``config`` could not open, if a certificate it needs is outside its
    dates (see the module docstring); None otherwise (or without TLS)."""
    now = now or datetime.datetime.now(datetime.UTC)
    problems = describe_problems(client_certificates(config, timeout_s=timeout_s), now)
    if problems is None:
        return None
    router = ", ".join(config.connect) or "(no endpoint)"
    return CertificateError(
        f"{problems}. No new session with the router at {router} can open: make new "
        "certificates and restart the router and the services with them (docs/security.md, "
        "'Certificate lifetime and rotation')"
    )
