"""Run the grid's cells as ``bpp`` subprocesses, resuming across sessions.

Each cell's run directory is ``root / preset / run_id`` (the learner's
``output_dir / run_id``) and holds, besides the run itself, ``reproduce.json``:
the cell, its command, and one record per leg (exit status, wall and CPU seconds).
Before a leg the runner decides from the directory alone:

* ``done``: ``reproduce.json`` says the run finished at the cell's
  ``total_steps`` or beyond: skipped;
* ``resume``: a checkpoint exists: ``--resume`` (a raised ``total_steps``
  continues a finished run this way too);
* ``restart``: the directory holds a run without a checkpoint: ``--overwrite``;
* ``fresh``: nothing there yet.

Logs of each leg are appended to ``root / preset / logs / run_id.log``.
Cells run one at a time by default; ``jobs > 1`` runs that many cells
side by side, each still its own single process.
"""

from __future__ import annotations

import json
import os
import shlex
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict
from pathlib import Path
from typing import Any, Literal

from benchmarks.reproduce.grid import Cell
from services.checkpoint import latest_checkpoint
from services.config import env_overrides, load_config

__all__ = [
    "MARKER",
    "cell_state",
    "final_eval",
    "read_marker",
    "relative_to_repo",
    "run_cell",
    "run_cells",
    "run_dir",
]

MARKER = "reproduce.json"
State = Literal["done", "resume", "restart", "fresh"]


def run_dir(cell: Cell, root: Path) -> Path:
    return root / cell.preset / cell.run_id


def read_marker(directory: Path) -> dict[str, Any] | None:
    path = directory / MARKER
    return json.loads(path.read_text()) if path.is_file() else None


def _write_marker(directory: Path, marker: dict[str, Any]) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    tmp = directory / (MARKER + ".tmp")
    tmp.write_text(json.dumps(marker, indent=1) + "\n")
    tmp.replace(directory / MARKER)


def final_eval(directory: Path) -> dict[str, Any] | None:
    """The last ``eval`` record of the run's ``metrics.jsonl`` (None if there is none)."""
    path = directory / "metrics.jsonl"
    if not path.is_file():
        return None
    last = None
    for line in path.read_text().splitlines():
        if line.strip():
            record = json.loads(line)
            if record["kind"] == "eval":
                last = record
    return last


def cell_state(directory: Path, total_steps: int) -> State:
    """What the next leg of the run in ``directory`` does (module docstring)."""
    marker = read_marker(directory)
    if marker is not None and marker.get("finished") and marker.get("steps", 0) >= total_steps:
        return "done"
    if directory.is_dir() and latest_checkpoint(directory) is not None:
        return "resume"
    if (directory / "metrics.jsonl").exists() or (directory / "checkpoints").exists():
        return "restart"
    return "fresh"


def _free_router() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def run_cell(
    cell: Cell,
    root: Path,
    repo: Path,
    extra: Sequence[str] = (),
    python: str = sys.executable,
    log: Callable[[str], None] = print,
) -> State:
    """Run (or skip, or resume) ``cell``; returns the state it was found in.

    Raises ``RuntimeError`` if the leg ends (non-zero exit, or stopped) before
    ``total_steps``; its log names the cause.
    """
    output_dir = relative_to_repo(root / cell.preset, repo)
    directory = run_dir(cell, root)
    config = load_config(cell.config_path(repo), cell.overrides(output_dir, extra))
    state = cell_state(directory, config.total_steps)
    if state == "done":
        log(f"[reproduce] {cell.run_id}: done, skipped")
        return state
    router = _free_router() if cell.mode == "launch" else None
    command = cell.command(repo, output_dir, extra, router=router)
    args = [*command, *(["--resume"] if state == "resume" else [])]
    args += ["--overwrite"] if state == "restart" else []
    marker = (read_marker(directory) if state == "resume" else None) or {
        "cell": asdict(cell),
        "command": shlex.join(["bpp", *command]),
        "legs": [],
    }
    marker["finished"] = False
    leg: dict[str, Any] = {"state": state, "command": shlex.join(["bpp", *args])}
    leg["started_utc"] = _utc()
    marker["legs"].append(leg)
    if state != "restart":  # --overwrite deletes the directory: the marker is written after
        _write_marker(directory, marker)
    logs = root / cell.preset / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    log(f"[reproduce] {cell.run_id}: {state}: {leg['command']}")
    start = time.monotonic()
    with open(logs / f"{cell.run_id}.log", "a") as out:
        out.write(f"\n=== {_utc()} {state}: {leg['command']}\n")
        out.flush()
        child = subprocess.Popen(
            [python, "-m", "services.cli", *args],
            cwd=repo,
            stdout=out,
            stderr=subprocess.STDOUT,
            env=_child_env(repo),
        )
        rc, cpu_s = _wait_with_cpu(child)
    leg["rc"] = rc
    leg["wall_s"] = time.monotonic() - start
    leg["cpu_s"] = cpu_s
    record = final_eval(directory)
    # A launch stopped early exits 0 too: finished means the whole budget was trained.
    if rc == 0 and record is not None and int(record["step"]) >= config.total_steps:
        marker["finished"] = True
        marker["steps"] = int(record["step"])
        marker["wall_s"] = float(record["wall_s"])
    _write_marker(directory, marker)
    if not marker["finished"]:
        raise RuntimeError(
            f"{cell.run_id}: bpp exited {rc} before total_steps; "
            f"see {logs / (cell.run_id + '.log')}"
        )
    log(f"[reproduce] {cell.run_id}: finished in {leg['wall_s']:.0f} s")
    return state


def _wait_with_cpu(child: subprocess.Popen) -> tuple[int, float]:
    """Wait for ``child``; its exit status and the CPU seconds (user + system) it and the
    processes it waited for used, which, unlike wall-clock, do not grow with the load."""
    try:
        _, status, usage = os.wait4(child.pid, 0)
    except BaseException:
        child.kill()
        child.wait()
        raise
    child.returncode = os.waitstatus_to_exitcode(status)
    return child.returncode, usage.ru_utime + usage.ru_stime


def relative_to_repo(path: Path, repo: Path) -> Path:
    """``path`` relative to ``repo`` where it lies inside (commands then read the same anywhere)."""
    try:
        return path.resolve().relative_to(repo.resolve())
    except ValueError:
        return path


def _utc() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def _child_env(repo: Path) -> dict[str, str]:
    """This environment with the repository on ``PYTHONPATH`` (the children import it)."""
    env = dict(os.environ)
    path = env.get("PYTHONPATH", "")
    env["PYTHONPATH"] = str(repo) + (os.pathsep + path if path else "")
    return env


def run_cells(
    cells: Sequence[Cell],
    root: Path,
    repo: Path,
    extra: Sequence[str] = (),
    jobs: int = 1,
    python: str = sys.executable,
    log: Callable[[str], None] = print,
) -> dict[str, State | str]:
    """Run every cell (``jobs`` at a time); returns run_id -> state found, or ``"failed"``.

    A failed cell is reported and the others go on. Config variables in the
    environment (``BPP_SEED`` and the like) would change every cell unseen, so
    they are refused with ``ValueError``.
    """
    stray = env_overrides(os.environ)
    if stray:
        raise ValueError(
            "config environment variables would change every run: "
            + ", ".join(stray)
            + "; unset them, or pass the change with --set"
        )
    if jobs < 1:
        raise ValueError(f"jobs must be at least 1, got {jobs}")

    def one(cell: Cell) -> State | str:
        try:
            return run_cell(cell, root, repo, extra, python, log)
        except RuntimeError as err:
            log(f"[reproduce] {err}")
            return "failed"

    if jobs == 1:
        return {cell.run_id: one(cell) for cell in cells}
    with ThreadPoolExecutor(jobs) as pool:
        return dict(zip([c.run_id for c in cells], pool.map(one, cells), strict=True))
