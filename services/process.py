"""What every service process does first: logging, signals, threads."""

from __future__ import annotations

import logging
import signal
import sys
import threading

import torch

__all__ = ["service_process"]


def service_process(role: str, threads: int) -> threading.Event:
    """Set up logging (``<time> <role> <level> <message>`` on stderr) and torch threads, and
    return an event that SIGTERM and SIGINT set, so the service can shut down in order."""
    logging.basicConfig(
        level=logging.INFO,
        format=f"%(asctime)s {role} %(levelname)s %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
        force=True,
    )
    torch.set_num_threads(threads)
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        logging.getLogger(__name__).info("%s: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    return stop
