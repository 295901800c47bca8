"""``bpp health``: whether a service of a run is up, for container healthchecks and probes.

Each check opens its own short Zenoh session, as the service's own config says
(``transport``), and is bounded by ``timeout_s``:

- every role: the session reaches the router (``transport.connect``);
- ``learner``: a learner's liveliness token ``bpp/<run>/alive/learner/*`` is
  present, and the learner publishes a metrics frame (``bpp/<run>/metrics/learner``)
  within ``timeout_s``. The learner's main loop publishes one every
  ``learner.metrics_every_s`` (2 s by default), also while it waits for actors,
  so this says its loop is running (not stuck, not dead), not that data flows: a
  learner waiting for its actors is healthy, and restarting it would not help.
  The frame's step and update count are reported, so successive checks show the
  progress;
- ``actor``: the actor's token ``bpp/<run>/alive/actor/<name>`` is present (an
  actor waiting for a learner is healthy);
- ``router`` and ``dashboard``: the router check alone.

In a secure run each check logs in with the role's own files (compose and
Kubernetes give a container no other role's), the router's with its own
certificate and password. When the session cannot open because a TLS
certificate is out of date, the check says "certificate expired", naming the
certificate and when (:mod:`services.certificates`), not "router not reached".
A healthy check whose own certificate or CA expires within
:data:`EXPIRY_WARNING` says so at the end of its line.
"""

from __future__ import annotations

import datetime
import math
import threading
from dataclasses import dataclass
from typing import Any, Literal

from services.certificates import CertificateError, client_certificates, utc_text
from services.config import RunConfig, TransportConfig

__all__ = ["EXPIRY_WARNING", "ROLES", "HealthReport", "check_health"]

ROLES = ("router", "learner", "actor", "dashboard")
Role = Literal["router", "learner", "actor", "dashboard"]
#: A healthy check names a certificate of its own that expires sooner than this.
EXPIRY_WARNING = datetime.timedelta(days=7)


@dataclass(frozen=True)
class HealthReport:
    """The outcome of one check: ``healthy``, and one line saying what was seen."""

    healthy: bool
    detail: str


def _tokens(session: Any, key: str, timeout_s: float) -> list[str]:
    replies = session.liveliness().get(key, timeout=timeout_s)
    return sorted(str(r.ok.key_expr) for r in replies if r.ok is not None)


def _learner_heartbeat(
    session: Any, config: RunConfig, timeout_s: float
) -> tuple[int, float] | None:
    """``(step, n_updates)`` of the first learner metrics frame within ``timeout_s``."""
    from services.wire import Limits, WireError, decode_metrics

    limits = Limits.from_config(config.transport)
    seen = threading.Event()
    result: list[tuple[int, float]] = []

    def on_sample(sample: Any) -> None:
        if seen.is_set():
            return
        try:
            report = decode_metrics(sample.payload.to_bytes(), config.run_id, limits, "learner")
        except WireError:
            return  # not a valid frame: no evidence that the learner runs
        result.append((report.step, report.values.get("n_updates", math.nan)))
        seen.set()

    subscriber = session.declare_subscriber(f"bpp/{config.run_id}/metrics/learner", on_sample)
    try:
        seen.wait(timeout_s)
    finally:
        subscriber.undeclare()
    return result[0] if result else None


def _expiry_note(transport: TransportConfig) -> str:
    """``"; certificate ... expires at ..."`` for the client's own certificates (its CA and
    its own) that expire within :data:`EXPIRY_WARNING`, else empty."""
    now = datetime.datetime.now(datetime.UTC)
    soon = [
        c
        for c in client_certificates(transport, probe_router=False)
        if c.not_after - now < EXPIRY_WARNING
    ]
    return "".join(
        f"; {c.label} ({c.common_name}) expires at {utc_text(c.not_after)}, in "
        f"{(c.not_after - now).total_seconds() / 86400:.1f} days: rotate it (docs/security.md)"
        for c in soon
    )


def check_health(
    config: RunConfig, role: Role, actor: str | None = None, timeout_s: float = 10.0
) -> HealthReport:
    """Check ``role`` of the run ``config.run_id`` (see the module docstring).

    ``actor`` is the actor's name (``actor<index>``), required for ``role="actor"``.
    """
    from services.transport import open_zenoh

    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}; roles: {', '.join(ROLES)}")
    if role == "actor" and not actor:
        raise ValueError("an actor's check needs its name (actor<index>)")
    if timeout_s <= 0:
        raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
    router = ", ".join(config.transport.connect) or "(peers)"
    try:
        session = open_zenoh(config.transport, deadline_s=timeout_s, log_every_s=math.inf)
    except CertificateError as err:
        return HealthReport(False, str(err))
    except ConnectionError as err:
        return HealthReport(False, f"router not reached: {err}")
    report = _check(session, config, role, actor, timeout_s, router)
    if not report.healthy:
        return report
    return HealthReport(True, report.detail + _expiry_note(config.transport))


def _check(
    session: Any, config: RunConfig, role: Role, actor: str | None, timeout_s: float, router: str
) -> HealthReport:
    """The role's check on an open ``session``, which it closes."""
    try:
        prefix = f"bpp/{config.run_id}/alive"
        if role == "learner":
            tokens = _tokens(session, f"{prefix}/learner/*", timeout_s)
            if not tokens:
                return HealthReport(False, f"router {router} reached; no learner is alive")
            beat = _learner_heartbeat(session, config, timeout_s)
            if beat is None:
                return HealthReport(
                    False,
                    f"router {router} reached; {tokens[-1].rsplit('/', 1)[1]} is alive but "
                    f"published no metrics within {timeout_s:g} s",
                )
            step, updates = beat
            name = tokens[-1].rsplit("/", 1)[1]
            return HealthReport(True, f"{name} runs: step {step}, {updates:.0f} updates")
        if role == "actor":
            if not _tokens(session, f"{prefix}/actor/{actor}", timeout_s):
                return HealthReport(False, f"router {router} reached; {actor} is not alive")
            return HealthReport(True, f"{actor} is alive")
        return HealthReport(True, f"router {router} reached")
    finally:
        session.close()
