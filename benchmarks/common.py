"""Shared helpers of the benchmarks: PETSc event timers, JSON output, tables."""

from __future__ import annotations

import json
import platform
import subprocess
import sys
import time
from pathlib import Path

from petsc4py import PETSc

RESULTS = Path(__file__).parent / "results"
EVENTS = ("MatLUFactorSym", "MatLUFactorNum", "MatSolve")


def start_petsc_log() -> None:
    """Turn on PETSc's event log (needed for the factorisation/solve split)."""
    PETSc.Log.begin()


def event_times() -> dict[str, float]:
    """Accumulated time (s) of the LU events so far."""
    return {name: PETSc.Log.Event(name).getPerfInfo()["time"] for name in EVENTS}


class EventClock:
    """Time spent in LU factorisation and triangular solves between enter and exit."""

    def __enter__(self):
        self._start = event_times()
        self._t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        end = event_times()
        self.wall = time.perf_counter() - self._t0
        self.factorisation = (
            end["MatLUFactorSym"]
            - self._start["MatLUFactorSym"]
            + end["MatLUFactorNum"]
            - self._start["MatLUFactorNum"]
        )
        self.triangular_solve = end["MatSolve"] - self._start["MatSolve"]
        return False


def workbench_command(ranks: int, *args: str) -> list[str]:
    """``mpirun -n RANKS python -m workbench ARGS`` with the venv's own ``mpirun`` and Python."""
    mpirun = Path(sys.executable).with_name("mpirun")
    return [str(mpirun), "-n", str(ranks), sys.executable, "-m", "workbench", *args]


def machine() -> dict:
    """What the numbers were measured on."""
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=False
        ).stdout.strip()
    except OSError:
        commit = ""
    return {
        "host": platform.node(),
        "cpu": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "commit": commit,
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }


def write_json(name: str, payload: dict) -> Path:
    """Write ``benchmarks/results/NAME.json`` atomically."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(payload, indent=1))
    tmp.replace(path)
    return path


def newest_rows(stem: str, accept=lambda payload: True) -> dict[str, tuple[dict, str, dict]]:
    """Rows of ``results/STEM-*.json`` (subset runs) by label, each from the newest run.

    Newest by the date each file records (a fresh checkout's file times are all alike); files
    whose payload ``accept`` rejects are skipped. Returns ``{label: (row, file, machine)}``.
    """
    payloads = [
        (path.name, json.loads(path.read_text())) for path in RESULTS.glob(f"{stem}-*.json")
    ]
    payloads.sort(key=lambda item: (item[1]["machine"]["date"], item[0]))
    found = {}
    for name, payload in payloads:
        if accept(payload):
            for row in payload["rows"]:
                found[row["label"]] = (row, name, payload["machine"])
    return found


def table(rows: list[dict], columns: list[tuple[str, str, str]]) -> str:
    """A plain-text table; ``columns`` are (key, header, format)."""
    head = [h for _, h, _ in columns]
    body = []
    for r in rows:
        cells = []
        for key, _, fmt in columns:
            v = r.get(key)
            cells.append("-" if v is None else format(v, fmt) if fmt else str(v))
        body.append(cells)
    widths = [
        max(len(h), *(len(b[i]) for b in body)) if body else len(h) for i, h in enumerate(head)
    ]
    line = "  ".join(h.rjust(w) for h, w in zip(head, widths, strict=True))
    out = [line, "-" * len(line)]
    out += ["  ".join(c.rjust(w) for c, w in zip(b, widths, strict=True)) for b in body]
    return "\n".join(out)
