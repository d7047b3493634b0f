"""``disco pilots``: fit the human model (to the paper's No Copilot rows or a study's trials),
list and show stored pilots, and name every human-model parameter.

``fit --paper TASK`` fits the ``calibrated`` pilot (``--write-calibrated`` writes it into the
shipped ``study/calibrated_pilots.json``); ``fit --study ID --name NAME`` stores a named pilot in
``--db`` that every ``--pilot`` option accepts.
"""

from __future__ import annotations

import json
from dataclasses import fields
from typing import Annotated, Any

import typer
from tqdm import tqdm

from study.cli_options import DbOption

pilots_app = typer.Typer(
    help="Surrogate pilots: fit the human model to people, list the stored ones.",
    no_args_is_help=True,
)


def _print(obj: Any) -> None:
    typer.echo(json.dumps(obj, indent=2, default=str))


@pilots_app.command("fit")
def pilots_fit(
    paper: Annotated[
        str | None, typer.Option(help="fit to the paper's No Copilot row of this task")
    ] = None,
    study: Annotated[int | None, typer.Option(help="fit to this study's trials")] = None,
    condition: Annotated[str, typer.Option(help="the study's condition to fit")] = "No Copilot",
    name: Annotated[str | None, typer.Option(help="store the study's fit under this name")] = None,
    include_bots: Annotated[
        bool, typer.Option(help="count bots' trials too (a synthetic check of the fit)")
    ] = False,
    free: Annotated[
        str | None, typer.Option(help="comma-separated parameters to fit (default: the task's)")
    ] = None,
    episodes: Annotated[
        int | None,
        typer.Option(
            help="simulated episodes per evaluation (default: fit_human_model's for --paper, "
            "the number of trials for --study)"
        ),
    ] = None,
    evaluations: Annotated[int, typer.Option(help="evaluations of the objective at most")] = 60,
    design: Annotated[int, typer.Option(help="Latin-hypercube points before Nelder-Mead")] = 12,
    seed: Annotated[int, typer.Option(help="seed of the episodes and of the design")] = 0,
    write_calibrated: Annotated[
        bool, typer.Option(help="with --paper: write the fit into study/calibrated_pilots.json")
    ] = False,
    db: DbOption = None,
) -> None:
    """Fit the human model; prints the fit (parameters, targets, simulated, residuals)."""
    from study.pilot_fit import PAPER_NO_COPILOT, fit_human_model, fit_plan
    from study.pilot_store import PilotStoreError

    if (paper is None) == (study is None):
        raise PilotStoreError("give exactly one of --paper TASK and --study ID")
    if paper is not None and (name is not None or include_bots or condition != "No Copilot"):
        raise PilotStoreError("--name, --condition and --include-bots are for --study fits")
    if study is not None and write_calibrated:
        raise PilotStoreError("--write-calibrated is for --paper fits")
    free_list = None if free is None else [f.strip() for f in free.split(",") if f.strip()]
    if free_list is not None and len(set(free_list)) != len(free_list):
        raise PilotStoreError(f"--free names a parameter twice: {free}")
    bar = tqdm(total=evaluations, desc="fit", unit="eval", leave=False)

    def tick(n: int, value: float) -> None:
        bar.update(n - bar.n)
        bar.set_postfix(objective=f"{value:.3g}")

    try:
        if paper is not None:
            from sim.tasks import task_spec

            task = task_spec(paper).name
            result = fit_human_model(
                task,
                PAPER_NO_COPILOT[task],
                plan=fit_plan(task, free_list),
                **({} if episodes is None else {"episodes": episodes}),
                seed=seed,
                max_evaluations=evaluations,
                design_points=design,
                on_evaluation=tick,
            )
            out = result.as_dict()
            if write_calibrated:
                command = (
                    f"disco pilots fit --paper {task} --episodes {result.episodes} "
                    f"--evaluations {evaluations} --design {design} --seed {seed} "
                    + (f"--free {','.join(free_list)} " if free_list else "")
                    + "--write-calibrated"
                )
                out["written"] = str(_write_calibrated(task, out, command))
        else:
            from study.db import open_database
            from study.pilot_store import check_name_free, fit_study_pilot, save_pilot

            assert study is not None
            engine = open_database(db)
            if name is not None:
                name = check_name_free(engine, name)
            data, result = fit_study_pilot(
                engine,
                study,
                condition=condition,
                include_bots=include_bots,
                free=free_list,
                episodes=episodes,
                seed=seed,
                max_evaluations=evaluations,
                design_points=design,
                on_evaluation=tick,
            )
            source = {
                "study": study,
                "condition": condition,
                "trials": data["trials"],
                "trial_ids": data["trial_ids"],
                "participants": data["participants"],
                "include_bots": include_bots,
            }
            out = {"source": source, **result.as_dict()}
            if name is not None:
                save_pilot(engine, name, result, source)
                out["stored_as"] = name
    finally:
        bar.close()
    out.pop("history", None)
    _print(out)


def _write_calibrated(task: str, fit: dict[str, Any], command: str) -> Any:
    from sim.version import code_version
    from study.pilots import CALIBRATED_FILE

    table = json.loads(CALIBRATED_FILE.read_text()) if CALIBRATED_FILE.exists() else {}
    entry = {k: v for k, v in fit.items() if k != "history"}
    entry["code_version"] = code_version()
    entry["command"] = command
    table[task] = entry
    CALIBRATED_FILE.write_text(json.dumps(table, indent=2, sort_keys=True) + "\n")
    return CALIBRATED_FILE


@pilots_app.command("list")
def pilots_list(db: DbOption = None) -> None:
    """The stored pilots (name, task, human model, source, fit residuals)."""
    from study.db import open_database
    from study.pilot_store import list_pilots

    _print(list_pilots(open_database(db)))


@pilots_app.command("show")
def pilots_show(
    name: Annotated[str, typer.Argument(help="a built-in kind or a stored pilot's name")],
    task: Annotated[str, typer.Option(help="the task (for a built-in kind)")] = "intersection",
    db: DbOption = None,
) -> None:
    """One pilot's full config (human model, corruption) and, for a fitted one, its fit."""
    from core.kinds import PILOT_KINDS
    from sim.tasks import task_spec
    from study.cli_options import cli_pilot

    if name in PILOT_KINDS:
        task = task_spec(task).name
        out: dict[str, Any] = cli_pilot(name, task, None, db).as_dict()
        if name == "calibrated":
            from study.pilots import calibrated_fit

            out["fit"] = calibrated_fit(task)
        _print(out)
        return
    from study.db import open_database
    from study.pilot_store import get_pilot, pilot_summary

    row = get_pilot(open_database(db), name)
    _print({**pilot_summary(row), "fit": row.fit})


@pilots_app.command("delete")
def pilots_delete(
    name: Annotated[str, typer.Argument(help="a stored pilot's name")], db: DbOption = None
) -> None:
    """Delete a stored pilot (results that used it keep its full config)."""
    from study.db import open_database
    from study.pilot_store import delete_pilot

    delete_pilot(open_database(db), name)
    typer.echo(f"deleted pilot {name!r}")


@pilots_app.command("params")
def pilots_params() -> None:
    """Every human-model parameter with its default (what --pilot-set accepts)."""
    from study.pilots import HumanModel

    for f in fields(HumanModel):
        typer.echo(f"{f.name} = {f.default}")
