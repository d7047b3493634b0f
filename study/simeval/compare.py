"""``disco compare``: No Copilot, State-Based and DiSCo at the paper's settings, with the tests.

Each condition runs ``repeats`` × ``episodes`` episodes (the same episode seeds and goals for
every condition). Every measure is compared over the per-repeat values (paper Table 1: the 10
per-repeat success rates of 50 episodes each): Kruskal-Wallis across the conditions and
pairwise Wilcoxon rank-sum tests, Holm-corrected over the pairs of each measure, both from
:func:`analysis.compare_groups`. "DiSCo leads" a baseline when its mean is higher and the
Holm-adjusted p is below ``alpha`` (default 0.01).
"""

from __future__ import annotations

import csv
import io
import json
import math
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from analysis import compare_groups
from analysis.csvsafe import safe_text
from analysis.stats import PAIR_TEST_DESCRIPTIONS, check_alpha, check_test
from core.hashing import file_sha256
from study.pilots import PilotConfig
from study.simeval.conditions import (
    Condition,
    check_counts,
    check_pilot,
    check_task,
    paper_conditions,
    resolve_checkpoints,
    task_measures,
)
from study.simeval.errors import SimEvalError
from study.simeval.jobs import CellJob, run_jobs, snapshot

#: Column title and desirable direction of each measure (None: no better direction).
MEASURES: dict[str, tuple[str, str | None]] = {
    "success_rate": ("Success", "up"),
    "crash_rate": ("Crash", "down"),
    "wrong_rate": ("Wrong", "down"),
    "timeout_rate": ("Timeout", "down"),
    "mean_time_s": ("Time (s)", "down"),
    "mean_collisions": ("Collisions", "down"),
    "correct_drawer_rate": ("Correct drawer", "up"),
    "correct_object_rate": ("Correct object", "up"),
}
_ARROW = {"up": " ↑", "down": " ↓", None: ""}


def short_name(measure: str) -> str:
    """``success_rate`` → ``success``, ``mean_time_s`` → ``time_s``."""
    return measure.removeprefix("mean_").removesuffix("_rate")


def direction(task: str, measure: str) -> str | None:
    """Which way is better; time has none on the intersection (a crash ends an episode early)."""
    if task == "intersection" and measure == "mean_time_s":
        return None
    return MEASURES[measure][1]


def _finite(x: Any) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _mean(values: Sequence[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return sum(vals) / len(vals) if vals else None


def condition_statistics(
    task: str,
    per_repeat: dict[str, dict[str, list[float | None]]],
    test: str = "mannwhitney",
    alpha: float = 0.01,
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Kruskal-Wallis rows and pairwise rows for every measure of ``task``.

    ``per_repeat``: condition label → measure → per-repeat values (None = no value).
    """
    kruskal_rows: list[dict[str, Any]] = []
    pair_rows: list[dict[str, Any]] = []
    for measure in task_measures(task):
        groups = {
            label: [float("nan") if v is None else float(v) for v in m[measure]]
            for label, m in per_repeat.items()
        }
        kw, pairs = compare_groups(groups, test=test, alpha=alpha, task=task, measure=measure)  # type: ignore[arg-type]
        kruskal_rows.append(
            {
                "measure": measure,
                "H": _finite(kw.H),
                "df": kw.df,
                "p": _finite(kw.p),
                "epsilon_sq": _finite(kw.epsilon_sq),
                "significant": kw.significant,
                "note": kw.note,
            }
        )
        for pr in pairs:
            pair_rows.append(
                {
                    "measure": measure,
                    "a": pr.a,
                    "b": pr.b,
                    "statistic": _finite(pr.z),
                    "p": _finite(pr.p),
                    "p_holm": _finite(pr.p_holm),
                    "significant": pr.significant,
                    "U": _finite(pr.U),
                    "rank_biserial": _finite(pr.rank_biserial),
                    "mean_a": _mean(per_repeat[pr.a][measure]),
                    "mean_b": _mean(per_repeat[pr.b][measure]),
                    "note": pr.note,
                }
            )
    return kruskal_rows, pair_rows


def disco_lead(
    conditions: Sequence[dict[str, Any]], tests: Sequence[dict[str, Any]], alpha: float
) -> list[dict[str, Any]]:
    """For each DiSCo condition: is its success rate higher than each baseline's, significantly?"""
    baselines = [c for c in conditions if c["copilot"] in ("none", "state-based")]
    out = []
    for c in conditions:
        if c["copilot"] != "disco":
            continue
        vs = []
        for b in baselines:
            row = next(
                (
                    t
                    for t in tests
                    if t["measure"] == "success_rate"
                    and {t["a"], t["b"]} == {c["label"], b["label"]}
                ),
                None,
            )
            p_holm = None if row is None else row["p_holm"]
            higher = (c["success_rate"] or 0.0) > (b["success_rate"] or 0.0)
            vs.append(
                {
                    "baseline": b["label"],
                    "baseline_success_rate": b["success_rate"],
                    "p": None if row is None else row["p"],
                    "p_holm": p_holm,
                    "higher": higher,
                    "significant": bool(higher and p_holm is not None and p_holm < alpha),
                }
            )
        out.append(
            {
                "label": c["label"],
                "success_rate": c["success_rate"],
                "vs": vs,
                "leads_all_baselines": bool(vs) and all(v["significant"] for v in vs),
            }
        )
    return out


def compare(
    task: str,
    pilot: PilotConfig | str = "corrupted",
    episodes: int = 50,
    repeats: int = 10,
    seed: int = 0,
    *,
    conditions: Sequence[Condition] | None = None,
    checkpoints: dict[str, str | Path | None] | None = None,
    test: str = "mannwhitney",
    alpha: float = 0.01,
    workers: int | None = None,
    ray_address: str | None = None,
    batch_size: int | None = None,
    progress: Callable[[], None] | None = None,
) -> dict[str, Any]:
    """Run the conditions (default: :func:`paper_conditions`) and test them; one plain dict.

    Keys: ``task, pilot, episodes, repeats, seed, test, alpha, conditions`` (label, copilot
    settings, every measure, ``per_repeat_<measure>`` lists, seconds), ``kruskal``, ``tests``
    (pairwise: measure, a, b, statistic = z, p, p_holm, …), ``disco_lead``, ``failures``.
    """
    task = check_task(task)
    pilot_cfg = check_pilot(pilot, task)
    check_counts(episodes, repeats)
    test = check_test(test)
    alpha = check_alpha(alpha)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise SimEvalError(f"seed must be an integer, got {seed!r}")
    conds = list(conditions) if conditions is not None else paper_conditions(task)
    if not conds:
        raise SimEvalError("no conditions to compare")
    labels = [c.label for c in conds]
    if len(set(labels)) != len(labels):
        raise SimEvalError(f"condition labels must be unique, got {labels}")
    paths = resolve_checkpoints(task, conds, checkpoints)
    with tempfile.TemporaryDirectory(prefix="disco-compare-") as tmp:
        copies = snapshot(paths, tmp)  # every condition reads the same bytes
        shas = {k: file_sha256(v) for k, v in copies.items()}
        result = _run(
            task,
            pilot_cfg,
            episodes,
            repeats,
            seed,
            conds,
            copies,
            workers,
            ray_address,
            batch_size,
            progress,
        )
    results, failures, seconds = result
    rows: list[dict[str, Any]] = []
    per_repeat: dict[str, dict[str, list[float | None]]] = {}
    for i, c in enumerate(conds):
        res = results.get(f"c{i}")
        if res is None:
            continue
        row: dict[str, Any] = {"label": c.label, **c.params()}
        row.update(res["summary"])
        series = {m: [rep[m] for rep in res["per_repeat"]] for m in task_measures(task)}
        for m, values in series.items():
            row[f"per_repeat_{short_name(m)}"] = values
        row["seconds"] = res["seconds"]
        rows.append(row)
        per_repeat[c.label] = series
    kruskal_rows, pair_rows = (
        condition_statistics(task, per_repeat, test, alpha) if len(rows) >= 2 else ([], [])
    )
    return {
        "task": task,
        "pilot": pilot_cfg.kind,
        "episodes": episodes,
        "repeats": repeats,
        "seed": seed,
        "test": test,
        "test_description": PAIR_TEST_DESCRIPTIONS[test] + "; Holm over the pairs of a measure",
        "alpha": alpha,
        "pilot_config": pilot_cfg.as_dict(),
        "checkpoints": {k: {"path": v, "sha256": shas[k]} for k, v in paths.items()},
        "copilot_configs": {c.label: c.copilot.to_dict() for c in conds},
        "conditions": rows,
        "kruskal": kruskal_rows,
        "tests": pair_rows,
        "disco_lead": disco_lead(rows, pair_rows, alpha),
        "failures": failures,
        "seconds": seconds,
    }


def _run(
    task: str,
    pilot: PilotConfig,
    episodes: int,
    repeats: int,
    seed: int,
    conds: Sequence[Condition],
    paths: dict[str, str],
    workers: int | None,
    ray_address: str | None,
    batch_size: int | None,
    progress: Callable[[], None] | None,
) -> tuple[dict[str, dict[str, Any]], list[dict[str, Any]], float]:
    """Run every condition as a job; results by job key, failures, wall seconds."""
    jobs = []
    for i, c in enumerate(conds):
        kind = {"disco": "diffusion", "state-based": "state-based"}.get(c.kind)
        jobs.append(
            CellJob(
                key=f"c{i}",
                task=task,
                pilot=pilot.as_dict(),
                copilot=c.copilot.to_dict(),
                episodes=episodes,
                repeats=repeats,
                seed=seed,
                checkpoint=paths.get(kind) if kind else None,
                batch_size=batch_size,
            )
        )
    results: dict[str, dict[str, Any]] = {}
    failures: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    run_jobs(
        jobs,
        lambda job, res: results.__setitem__(job.key, res),
        lambda job, msg: failures.append(
            {"label": conds[int(job.key[1:])].label, "params": job.describe(), "error": msg}
        ),
        workers=workers,
        ray_address=ray_address,
        progress=progress,
    )
    return results, failures, time.perf_counter() - t0


# ------------------------------------------------------------------------------- rendering
def _num(x: float | None, digits: int = 3) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


def _p(x: float | None) -> str:
    if x is None:
        return "–"
    return f"{x:.2e}" if x < 1e-3 else f"{x:.4f}"


def _sd(values: Sequence[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    if len(vals) < 2:
        return None
    m = sum(vals) / len(vals)
    return math.sqrt(sum((v - m) ** 2 for v in vals) / (len(vals) - 1))


def to_markdown(result: dict[str, Any]) -> str:
    """The paper-format table (mean over all episodes ± SD over repeats), then the tests."""
    task = result["task"]
    measures = task_measures(task)
    lines = [
        f"## {task}: {result['pilot']} pilot, {result['repeats']} × {result['episodes']} "
        f"episodes per condition, seed {result['seed']}",
        "",
    ]
    head = ["Condition"] + [MEASURES[m][0] + _ARROW[direction(task, m)] for m in measures]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    conds = result["conditions"]
    best: dict[str, float | None] = {}
    for m in measures:
        vals = [c[m] for c in conds if c[m] is not None]
        d = direction(task, m)
        best[m] = None if not vals or d is None else (max(vals) if d == "up" else min(vals))
    for c in conds:
        cells = [c["label"]]
        for m in measures:
            digits = 2 if m in ("mean_time_s", "mean_collisions") else 3
            text = _num(c[m], digits)
            sd = _sd(c[f"per_repeat_{short_name(m)}"])
            if c[m] is not None and best[m] is not None and abs(c[m] - best[m]) < 1e-12:
                text = f"**{text}**"
            if sd is not None:
                text += f" ± {sd:.{digits}f}"
            cells.append(text)
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "Mean over all episodes ± SD over the repeats; best in bold.",
        "",
        f"Kruskal-Wallis across conditions (over the per-repeat values, α = {result['alpha']}):",
        "",
        "| Measure | H | df | p | significant |",
        "|---|---|---|---|---|",
    ]
    for k in result["kruskal"]:
        sig = "yes" if k["significant"] else "no"
        lines.append(
            f"| {MEASURES[k['measure']][0]} | {_num(k['H'], 2)} | {k['df']} | {_p(k['p'])} | "
            f"{sig} |"
        )
    lines += [
        "",
        f"Pairwise: {result['test_description']}; z > 0 when A is higher.",
        "",
        "| Measure | A | B | mean A | mean B | z | p | p (Holm) | significant |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    untestable = [t for t in result["tests"] if t["p"] is None]
    for t in result["tests"]:
        if t["p"] is None:
            continue
        lines.append(
            f"| {MEASURES[t['measure']][0]} | {t['a']} | {t['b']} | {_num(t['mean_a'])} | "
            f"{_num(t['mean_b'])} | {_num(t['statistic'], 2)} | {_p(t['p'])} | "
            f"{_p(t['p_holm'])} | {'yes' if t['significant'] else 'no'} |"
        )
    if untestable:
        lines.append(
            f"\n{len(untestable)} pairs with all values equal are not testable (listed in the "
            "CSV / JSON)."
        )
    lines.append("")
    for lead in result["disco_lead"]:
        parts = [
            f"vs {v['baseline']} {_num(v['baseline_success_rate'])}: "
            f"{'higher' if v['higher'] else 'not higher'}, p (Holm) {_p(v['p_holm'])}"
            for v in lead["vs"]
        ]
        verdict = "yes" if lead["leads_all_baselines"] else "no"
        lines.append(
            f"- {lead['label']}, success {_num(lead['success_rate'])}: significantly above every "
            f"baseline at p < {result['alpha']}? **{verdict}** ({'; '.join(parts)})"
        )
    for f in result["failures"]:
        lines.append(f"- FAILED {f['label']}: {f['params']}: {f['error']}")
    return "\n".join(lines) + "\n"


def csv_text(rows: Sequence[dict[str, Any]], columns: Sequence[str]) -> str:
    """``rows`` as spreadsheet-safe CSV with ``columns`` (the compare and power tables)."""
    buf = io.StringIO()
    writer = csv.DictWriter(
        buf, fieldnames=list(columns), extrasaction="ignore", lineterminator="\n"
    )
    writer.writeheader()
    for row in rows:
        writer.writerow({k: _csv_cell(v) for k, v in row.items()})
    return buf.getvalue()


def _csv_cell(v: Any) -> Any:
    """Lists ``;``-joined; text (a condition label is the user's) spreadsheet-safe."""
    if isinstance(v, list):
        return ";".join("" if x is None else f"{x:g}" for x in v)
    return safe_text(v) if isinstance(v, str) else v


def conditions_csv(result: dict[str, Any]) -> str:
    """One row per condition: settings, measures and ``;``-joined per-repeat values."""
    task = result["task"]
    measures = task_measures(task)
    columns = ["task", "pilot", "episodes", "repeats", "seed", "label", "copilot", "gamma"]
    columns += ["rho", "beta", "seeding", *measures]
    columns += [f"per_repeat_{short_name(m)}" for m in measures] + ["seconds"]
    common = {k: result[k] for k in ("task", "pilot", "episodes", "repeats", "seed")}
    return csv_text([{**common, **c} for c in result["conditions"]], columns)


def tests_csv(result: dict[str, Any]) -> str:
    """The Kruskal-Wallis rows (a = b = "*") and the pairwise rows in one table."""
    rows = [
        {"test": "kruskal-wallis", "a": "*", "b": "*", "statistic": k["H"], **k}
        for k in result["kruskal"]
    ]
    rows += [{"test": result["test"], **t} for t in result["tests"]]
    columns = ["test", "measure", "a", "b", "statistic", "p", "p_holm", "significant"]
    return csv_text(rows, [*columns, "U", "rank_biserial", "epsilon_sq", "note"])


def write_outputs(result: dict[str, Any], out_dir: str | Path) -> list[Path]:
    """``compare.md``, ``compare.csv``, ``compare_tests.csv`` and ``compare.json`` in out_dir."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {
        "compare.md": to_markdown(result),
        "compare.csv": conditions_csv(result),
        "compare_tests.csv": tests_csv(result),
        "compare.json": json.dumps(result, indent=2, ensure_ascii=False) + "\n",
    }
    paths = []
    for name, text in files.items():
        path = out / name
        path.write_text(text, encoding="utf-8")
        paths.append(path)
    return paths
