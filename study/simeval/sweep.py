"""``disco sweep``: DiSCo over a γ × ρ grid (paper Fig. 3a; the arm tasks per seeding, Fig. 4a,b).

Every cell is one condition (``repeats`` × ``episodes`` episodes, the same episode seeds in every
cell) run as a :class:`~study.simeval.jobs.CellJob` on the chosen backend. Output folder:

- ``sweep.json``: the settings every cell shares (task, pilot, β, episodes, repeats, seed, the
  checkpoint and its sha256) — a rerun with other shared settings is refused;
- ``checkpoint-diffusion.pt``: a copy of the checkpoint, which every cell reads;
- ``cells.csv``: one row per finished cell, appended (and flushed) as each finishes, so an
  interrupted sweep resumes from the cells already written when the same command is rerun
  (a half-written last line is dropped); the grid itself may grow between runs;
- ``heatmap.png``: success rate per cell, one panel per seeding, best cell(s) outlined;
- ``seeding.csv`` (arm tasks): user-centric vs hybrid seeding over the grid;
- ``failures.csv``: cells that crashed in the last run, with their parameters and the error.

On Ray, a cell whose worker died is run again (:data:`~study.simeval.jobs.RAY_ATTEMPTS`); each
retry is reported to ``on_retry`` and listed under ``retries`` in the summary. Cells are seeded
from the sweep's seed alone, so ``cells.csv`` holds the same results on every backend.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from analysis import compare_groups
from analysis.csvsafe import safe_text
from core.hashing import file_sha256
from core.kinds import SEEDINGS
from policies.copilots import CopilotConfig
from sim.tasks import task_spec
from sim.version import code_version, library_versions
from study.pilots import PilotConfig
from study.simeval.conditions import (
    Condition,
    check_counts,
    check_pilot,
    check_ratio,
    check_task,
    resolve_checkpoints,
    task_measures,
)
from study.simeval.errors import SimEvalError
from study.simeval.jobs import CellJob, run_jobs, snapshot

MANIFEST = "sweep.json"
CELLS = "cells.csv"
HEATMAP = "heatmap.png"
SEEDING = "seeding.csv"
FAILURES = "failures.csv"
FORMAT = "disco-sweep/1"


def parse_list(text: str, name: str) -> list[float]:
    """``"0,0.1,0.5"`` → floats in [0, 1], unique, in the given order."""
    items = [t.strip() for t in str(text).split(",") if t.strip()]
    if not items:
        raise SimEvalError(f"{name} must list at least one value in [0, 1], got {text!r}")
    out: list[float] = []
    for item in items:
        try:
            value = float(item)
        except ValueError:
            raise SimEvalError(f"{name}: {item!r} is not a number") from None
        value = check_ratio(name.removesuffix("s"), value)
        if value not in out:
            out.append(value)
    return out


def _key(seeding: str, gamma: float, rho: float) -> str:
    return f"{seeding}|{gamma:.6g}|{rho:.6g}"


@dataclass(frozen=True)
class SweepSpec:
    """What a sweep evaluates; ``seedings`` default: those the task's compared DiSCo conditions
    use (:attr:`sim.tasks.TaskSpec.compared_seedings`: both on the arm tasks, user on the car)."""

    task: str
    gammas: tuple[float, ...]
    rhos: tuple[float, ...]
    pilot: PilotConfig | str = "corrupted"  # resolved to a PilotConfig
    episodes: int = 50
    repeats: int = 10
    seed: int = 0
    beta: float | None = None  # None: the task's preset
    seedings: tuple[str, ...] | None = None
    checkpoint: str | None = None  # diffusion checkpoint; None: the shipped one
    batch_size: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "task", check_task(self.task))
        object.__setattr__(self, "pilot", check_pilot(self.pilot, self.task))
        check_counts(self.episodes, self.repeats)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise SimEvalError(f"seed must be an integer, got {self.seed!r}")
        for name in ("gammas", "rhos"):
            values = tuple(getattr(self, name))
            if not values:
                raise SimEvalError(f"{name} must list at least one value in [0, 1]")
            object.__setattr__(self, name, tuple(check_ratio(name[:-1], v) for v in values))
        if self.beta is not None:
            check_ratio("beta", self.beta)
        seedings = self.seedings
        if seedings is None:
            seedings = task_spec(self.task).compared_seedings
        seedings = tuple(seedings)
        bad = [s for s in seedings if s not in SEEDINGS]
        if bad or not seedings:
            raise SimEvalError(f"seedings must be among {list(SEEDINGS)}, got {list(seedings)}")
        object.__setattr__(self, "seedings", seedings)

    def config(self, seeding: str, gamma: float, rho: float) -> CopilotConfig:
        over: dict[str, Any] = {"gamma": gamma, "rho": rho, "seeding": seeding}
        if self.beta is not None:
            over["beta"] = self.beta
        return CopilotConfig.preset(self.task, "disco", **over)

    @property
    def pilot_config(self) -> PilotConfig:
        assert isinstance(self.pilot, PilotConfig)
        return self.pilot

    def cells(self) -> list[tuple[str, float, float]]:
        """(seeding, γ, ρ) of every cell, seeding-major."""
        assert self.seedings is not None
        return [(s, g, r) for s in self.seedings for g in self.gammas for r in self.rhos]

    def shared(self, checkpoint: str) -> dict[str, Any]:
        """The settings every cell of this sweep shares (what a resumed run must match)."""
        cfg = self.config("user", 0.0, 0.0)
        return {
            "format": FORMAT,
            "task": self.task,
            "pilot": self.pilot_config.kind,
            "pilot_config": self.pilot_config.as_dict(),
            "episodes": self.episodes,
            "repeats": self.repeats,
            "seed": self.seed,
            "beta": cfg.beta,
            "copilot_seed": cfg.seed,
            "checkpoint_sha256": file_sha256(checkpoint),
        }


def cell_columns(task: str) -> list[str]:
    """The columns of ``cells.csv`` for ``task``."""
    measures = list(task_measures(task))
    return [
        "key",
        "task",
        "pilot",
        "seeding",
        "gamma",
        "rho",
        "beta",
        "episodes",
        "repeats",
        "seed",
        *measures,
        "per_repeat_success",
        "seconds",
        "worker_pid",
    ]


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    return str(v)


class CellStore:
    """``cells.csv``: finished cells, appended one whole line at a time."""

    def __init__(self, path: Path, task: str) -> None:
        self.path = path
        self.columns = cell_columns(task)
        self.rows: dict[str, dict[str, Any]] = {}
        self._load()

    def _load(self) -> None:
        if not self.path.exists():
            self._rewrite()
            return
        text = self.path.read_text(encoding="utf-8")
        clean = text.endswith("\n")
        if not clean:  # the last line was cut short: drop it whole
            text = text[: text.rfind("\n") + 1]
        lines = text.splitlines()
        clean = clean and bool(lines) and lines[0].split(",") == self.columns
        for row in csv.DictReader(io.StringIO(text)):
            if None in row or any(v is None for v in row.values()):
                clean = False  # a half-written line
                continue
            try:
                parsed = self._parse(row)
            except (KeyError, ValueError):
                clean = False
                continue
            self.rows[parsed["key"]] = parsed
        if not clean:
            self._rewrite()

    def _parse(self, row: dict[str, str]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k in self.columns:
            v = row[k]
            if k in ("key", "task", "pilot", "seeding"):
                out[k] = v
            elif k == "per_repeat_success":
                out[k] = [float(x) for x in v.split(";") if x]
            elif k in ("episodes", "repeats", "seed", "worker_pid"):
                out[k] = int(v) if v else None
            else:
                out[k] = float(v) if v else None
        if out["key"] != _key(out["seeding"], out["gamma"], out["rho"]):
            raise ValueError("inconsistent key")
        return out

    def _line(self, row: dict[str, Any]) -> str:
        buf = io.StringIO()
        values = [
            ";".join(repr(float(x)) for x in row[k]) if isinstance(row[k], list) else _fmt(row[k])
            for k in self.columns
        ]
        csv.writer(buf, lineterminator="\n").writerow(values)
        return buf.getvalue()

    def _rewrite(self) -> None:
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(",".join(self.columns) + "\n")
            for row in self.rows.values():
                fh.write(self._line(row))
        os.replace(tmp, self.path)

    def add(self, row: dict[str, Any]) -> None:
        """Append one finished cell (one write, flushed and synced)."""
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)
        try:
            os.write(fd, self._line(row).encode("utf-8"))
            os.fsync(fd)
        finally:
            os.close(fd)
        self.rows[row["key"]] = row


def _check_out(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SimEvalError(f"cannot create {out}: {exc.strerror}") from None
    if not out.is_dir():
        raise SimEvalError(f"{out} is not a folder")
    if not os.access(out, os.W_OK):
        raise SimEvalError(f"cannot write to {out}")


def _check_manifest(out: Path, shared: dict[str, Any]) -> None:
    path = out / MANIFEST
    if path.exists():
        try:
            old = json.loads(path.read_text(encoding="utf-8"))["shared"]
        except (OSError, ValueError, KeyError, TypeError):
            raise SimEvalError(f"{path} is not a sweep manifest; use an empty --out") from None
        if "pilot_config" not in old and "pilot" in old:
            # a manifest written before pilots carried their config ran the named pilot
            try:
                old["pilot_config"] = PilotConfig.named(old["pilot"], shared["task"]).as_dict()
            except ValueError:
                pass
        diff = [f"{k} {old.get(k)!r} -> {v!r}" for k, v in shared.items() if old.get(k) != v]
        if diff:
            raise SimEvalError(
                f"{out} holds a sweep with other settings ({'; '.join(diff)}); "
                "rerun with the same settings to resume, or use another --out"
            )


def sweep(
    spec: SweepSpec,
    out_dir: str | Path,
    *,
    workers: int | None = None,
    ray_address: str | None = None,
    progress: Callable[[], None] | None = None,
    on_start: Callable[[int, int], None] | None = None,
    on_retry: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Run the cells of ``spec`` not yet in ``out_dir`` and write the outputs; a summary dict.

    ``on_start(to_run, already_done)`` is called once the resume state is known;
    ``on_retry(entry)`` with each entry of the summary's ``retries`` as it happens.
    """
    out = Path(out_dir)
    _check_out(out)
    probe = Condition("probe", spec.config(spec.cells()[0][0], spec.gammas[0], spec.rhos[0]))
    checkpoint = resolve_checkpoints(
        spec.task, [probe], {"diffusion": spec.checkpoint} if spec.checkpoint else None
    )["diffusion"]
    shared = spec.shared(checkpoint)
    _check_manifest(out, shared)
    manifest = {
        "shared": shared,
        "checkpoint": checkpoint,
        "code_version": code_version(),
        "libraries": library_versions(),
    }
    (out / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
    copy = snapshot({"diffusion": checkpoint}, out)["diffusion"]  # what every cell reads
    store = CellStore(out / CELLS, spec.task)
    jobs = []
    for seeding, gamma, rho in spec.cells():
        key = _key(seeding, gamma, rho)
        if key in store.rows:
            continue
        jobs.append(
            CellJob(
                key=key,
                task=spec.task,
                pilot=spec.pilot_config.as_dict(),
                copilot=spec.config(seeding, gamma, rho).to_dict(),
                episodes=spec.episodes,
                repeats=spec.repeats,
                seed=spec.seed,
                checkpoint=copy,
                batch_size=spec.batch_size,
            )
        )
    done_before = len(spec.cells()) - len(jobs)
    if on_start is not None:
        on_start(len(jobs), done_before)
    failures: list[dict[str, Any]] = []
    retries: list[dict[str, Any]] = []

    def retried(job: CellJob, attempt: int, message: str) -> None:
        entry = {"key": job.key, "params": job.describe(), "attempt": attempt, "error": message}
        retries.append(entry)
        if on_retry is not None:
            on_retry(entry)

    def on_result(job: CellJob, res: dict[str, Any]) -> None:
        c = job.copilot
        row = {
            "key": job.key,
            "task": job.task,
            "pilot": job.pilot["kind"],
            "seeding": c["seeding"],
            "gamma": float(c["gamma"]),
            "rho": float(c["rho"]),
            "beta": float(c["beta"]),
            "episodes": job.episodes,
            "repeats": job.repeats,
            "seed": job.seed,
            **res["summary"],
            "per_repeat_success": [float(r["success_rate"]) for r in res["per_repeat"]],
            "seconds": float(res["seconds"]),
            "worker_pid": int(res["pid"]),
        }
        store.add(row)

    def on_error(job: CellJob, message: str) -> None:
        c = job.copilot
        failures.append(
            {
                "seeding": c["seeding"],
                "gamma": c["gamma"],
                "rho": c["rho"],
                "beta": c["beta"],
                "params": job.describe(),
                "error": message,
            }
        )

    t0 = time.perf_counter()
    try:
        run_jobs(
            jobs,
            on_result,
            on_error,
            workers=workers,
            ray_address=ray_address,
            progress=progress,
            on_retry=retried,
        )
    finally:
        _write_failures(out / FAILURES, failures)
    wall = time.perf_counter() - t0
    rows = [store.rows[k] for k in (_key(*c) for c in spec.cells()) if k in store.rows]
    written = [str(render_heatmap(spec, rows, out / HEATMAP))]
    seeding_rows: list[dict[str, Any]] = []
    if spec.task != "intersection":
        seeding_rows = seeding_comparison(rows)
        (out / SEEDING).write_text(_table_csv(seeding_rows), encoding="utf-8")
        written.append(str(out / SEEDING))
    return {
        "out": str(out),
        "task": spec.task,
        "pilot": spec.pilot_config.kind,
        "pilot_config": spec.pilot_config.as_dict(),
        "episodes": spec.episodes,
        "repeats": spec.repeats,
        "seed": spec.seed,
        "cells_total": len(spec.cells()),
        "cells_done": len(rows),
        "cells_resumed": done_before,
        "cells_run": len(jobs) - len(failures),
        "failures": failures,
        "retries": retries,
        "best": best_cells(rows),
        "seeding": seeding_rows,
        "checkpoint": checkpoint,
        "wall_s": wall,
        "files": [str(out / MANIFEST), str(out / CELLS), *written],
    }


def _write_failures(path: Path, failures: Sequence[dict[str, Any]]) -> None:
    if not failures:
        path.unlink(missing_ok=True)
        return
    path.write_text(_table_csv(failures), encoding="utf-8")


def _table_csv(rows: Sequence[dict[str, Any]]) -> str:
    if not rows:
        return ""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows(
        {k: safe_text(v) if isinstance(v, str) else v for k, v in r.items()} for r in rows
    )
    return buf.getvalue()


def best_cells(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The cells with the highest success rate, per seeding (ties all kept)."""
    out = []
    for seeding in dict.fromkeys(r["seeding"] for r in rows):
        mine = [r for r in rows if r["seeding"] == seeding]
        top = max(r["success_rate"] for r in mine)
        out += [
            {"seeding": seeding, "gamma": r["gamma"], "rho": r["rho"], "success_rate": top}
            for r in mine
            if math.isclose(r["success_rate"], top, abs_tol=1e-12)
        ]
    return out


def seeding_comparison(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """User-centric vs hybrid seeding over the grid: mean and best success, and a rank-sum test
    over the cells' success rates (:func:`analysis.compare_groups`, tie-corrected)."""
    by: dict[str, list[float]] = {}
    for r in rows:
        by.setdefault(r["seeding"], []).append(float(r["success_rate"]))
    test_p = None
    if len(by) == 2 and all(len(v) for v in by.values()):
        _, pairs = compare_groups(by, measure="cell success rate")
        p = pairs[0].p
        test_p = float(p) if math.isfinite(p) else None
    out = []
    for seeding, vals in by.items():
        best = next(r for r in rows if r["seeding"] == seeding and r["success_rate"] == max(vals))
        out.append(
            {
                "seeding": seeding,
                "cells": len(vals),
                "mean_success": sum(vals) / len(vals),
                "best_success": max(vals),
                "best_gamma": best["gamma"],
                "best_rho": best["rho"],
                "rank_sum_p": test_p,
            }
        )
    return out


def load_cells(out_dir: str | Path) -> list[dict[str, Any]]:
    """The finished cells of a sweep folder (for plots and reports)."""
    out = Path(out_dir)
    try:
        task = json.loads((out / MANIFEST).read_text(encoding="utf-8"))["shared"]["task"]
    except (OSError, ValueError, KeyError, TypeError):
        raise SimEvalError(f"{out} holds no sweep ({MANIFEST} missing or unreadable)") from None
    return list(CellStore(out / CELLS, task).rows.values())


def render_heatmap(spec: SweepSpec, rows: Sequence[dict[str, Any]], path: Path) -> Path:
    """Success rate per (γ, ρ), one panel per seeding; best cell(s) of a panel outlined."""
    from study.simeval.plots import heatmap_figure, save_figure

    fig = heatmap_figure(
        spec.task, spec.pilot_config.kind, spec.gammas, spec.rhos, spec.seedings or ("user",), rows
    )
    return save_figure(fig, path)
