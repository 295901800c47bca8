"""Helpers of the real-process service tests: configs, processes, waits, metrics, logs.

Every process a test starts runs in its own process group and is ended by it
(:class:`Procs`); every wait is bounded (:func:`wait_for`).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
NET = {
    "encoder": "pointnet",
    "pointnet": {"conv_widths": [8, 16], "head_widths": [16], "features_dim": 16},
    "hidden": [16],
}


def write_config(path: Path, run_id: str, output_dir: Path, **extra: Any) -> Path:
    """A small Wahba SAC-BPP run config (JSON, which is YAML) with ``extra`` fields on top."""
    data = {
        "run_id": run_id,
        "seed": 1,
        "env": {"num_envs": 4, "wahba": {"n_matches": 8}},
        "algo": "sac",
        "head": {"kind": "bpp_rotation"},
        "sac": {"buffer_size": 2000, "batch_size": 16, "learning_starts": 64, "net": NET},
        "total_steps": 1600,
        "eval_every": 0,
        "eval_episodes": 20,
        "log_every": 200,
        "output_dir": str(output_dir),
        "progress": False,
        "actor": {"steps_per_batch": 4, "max_unconsumed": 2},
        "learner": {"metrics_every_s": 0.5},
        **extra,
    }
    path.write_text(json.dumps(data))
    return path


class Procs:
    """``bpp`` processes started by a test, each in its own process group; all ended at exit.

    Each writes stdout and stderr to ``<tmp>/<name>.log``.
    """

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, *args: str, module: bool = True) -> subprocess.Popen:
        """``python -m services.cli *args``, or with ``module=False`` the command ``args``."""
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": str(ROOT)}
        command = [sys.executable, "-m", "services.cli", *args] if module else list(args)
        with open(self.tmp / f"{name}.log", "w") as log:  # the child keeps its own copy
            proc = subprocess.Popen(
                command,
                cwd=ROOT,
                stdout=log,
                stderr=subprocess.STDOUT,
                env=env,
                start_new_session=True,
            )
        self.procs[name] = proc
        return proc

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text()

    def stop(self, name: str, sig: signal.Signals = signal.SIGTERM, timeout_s: float = 15.0) -> int:
        proc = self.procs[name]
        if proc.poll() is None:
            os.killpg(proc.pid, sig)
        try:
            return proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            return proc.wait(5)

    def close(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(5)


def wait_for(predicate: Callable[[], Any], timeout_s: float, what: str) -> float:
    """Poll ``predicate`` every 50 ms until it is true; returns the ``time.monotonic()`` it
    first was. AssertionError naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return time.monotonic()
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def metrics_records(run_dir: Path) -> list[dict[str, Any]]:
    path = run_dir / "metrics.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line]


def rss_mb(pid: int) -> float:
    """Resident set size of process ``pid`` in MiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError(f"no VmRSS for pid {pid}")


class MetricsWatch:
    """A Zenoh client of the test's router that keeps the latest metrics of every source
    (``bpp/<run>/metrics/<source>``)."""

    def __init__(self, endpoint: str, run_id: str) -> None:
        import zenoh

        from services.config import TransportConfig
        from services.transport import zenoh_config
        from services.wire import decode_metrics

        self.run_id = run_id
        self.latest: dict[str, dict[str, float]] = {}
        self._lock = threading.Lock()
        self.session = zenoh.open(zenoh_config(TransportConfig(connect=[endpoint])))

        def on_metrics(sample: Any) -> None:
            source = str(sample.key_expr).rsplit("/", 1)[1]
            report = decode_metrics(sample.payload.to_bytes(), run_id, source=source)
            with self._lock:
                self.latest[source] = dict(report.values)

        self._sub = self.session.declare_subscriber(f"bpp/{run_id}/metrics/*", on_metrics)

    def get(self, source: str, key: str, default: float = 0.0) -> float:
        with self._lock:
            return self.latest.get(source, {}).get(key, default)

    def latest_of(self, source: str) -> dict[str, float]:
        """All values of ``source``'s latest metrics frame (one frame: consistent together)."""
        with self._lock:
            return dict(self.latest.get(source, {}))

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


@contextlib.contextmanager
def read_only(path: Path):
    """``path`` (a directory) made unwritable for this process while the block runs: mode
    0o555, or for root, which ignores modes, the immutable attribute (``chattr +i``)."""
    import shutil

    import pytest

    if os.geteuid() != 0:
        mode = path.stat().st_mode
        path.chmod(0o555)
        try:
            yield
        finally:
            path.chmod(mode)
        return
    chattr = shutil.which("chattr")
    if chattr is None or subprocess.run([chattr, "+i", str(path)]).returncode != 0:
        pytest.skip("running as root without a working chattr: cannot make a directory read-only")
    try:
        yield
    finally:
        subprocess.run([chattr, "-i", str(path)], check=True)
