"""``bpp router``: a Zenoh router started through zenoh's Python API (no extra binary).

Every service of a run connects to it as a client (``transport.connect``).
Routers on several hosts peer with each other when given each other's
endpoints (``--connect``), which is how a run spans hosts.
"""

from __future__ import annotations

import logging
import threading

from services.config import TransportConfig
from services.transport import zenoh_config

__all__ = ["run_router"]

_log = logging.getLogger(__name__)


def run_router(config: TransportConfig, listen: list[str], stop: threading.Event) -> None:
    """Serve as a Zenoh router on ``listen`` until ``stop`` is set; the session is closed."""
    import zenoh

    if not listen:
        raise ValueError("a router needs at least one --listen endpoint, e.g. tcp/0.0.0.0:7447")
    session = zenoh.open(zenoh_config(config, mode="router", listen=listen))
    try:
        _log.info("router listening on %s", ", ".join(listen))
        stop.wait()
    finally:
        session.close()
        _log.info("router closed")
