"""The ``disco`` command line.

Heavy imports (MuJoCo, torch) happen inside each command so ``disco --help`` stays instant. Any
``ValueError`` / ``OSError`` a command raises is bad input from the user: it is printed as one
line ``error: ...`` on standard error with exit code 2, never as a traceback.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Any

import click
import typer
from typer.core import TyperGroup

from app.admission import IDLE_RELEASE_S
from core.kinds import COPILOT_KINDS, SEEDINGS, choices
from study.cli_options import DbOption, PilotOption, PilotSetOption, cli_pilot

app = typer.Typer(
    name="disco",
    help="disco-study: shared-autonomy user studies with diffusion copilots (DiSCo, HRI '26).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)
bench_app = typer.Typer(help="Benchmarks: speed and memory, printed as JSON.", no_args_is_help=True)
app.add_typer(bench_app, name="bench")


class CliError(Exception):
    """A user-facing error: printed as one line, exit code 2."""


def _emit(obj: Any, as_json: bool) -> None:
    if as_json:
        typer.echo(json.dumps(obj, indent=2, default=_json_default))
    else:
        for key, value in obj.items():
            if isinstance(value, list | dict):
                value = json.dumps(value, default=_json_default)
            typer.echo(f"{key}: {value}")


def _json_default(obj: Any) -> Any:
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def _check_task(task: str) -> str:
    from sim.tasks import task_spec

    task_spec(task)
    return task


class DemosGroup(TyperGroup):
    """``disco demos``: subcommands, and ``disco demos TASK ...`` as the ``record`` command.

    An argument list that does not start with a subcommand's name (or ``--help``) is the
    ``record`` command's, so the recording keeps the form it has always had.
    """

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        if args and args[0] not in self.commands and args[0] not in ctx.help_option_names:
            from sim.tasks import TASK_NAMES

            if not args[0].startswith("-") and args[0] not in TASK_NAMES:
                raise CliError(
                    f"unknown task or command {args[0]!r}; tasks: {list(TASK_NAMES)}, "
                    f"commands: {sorted(self.commands)}"
                )
            args = ["record", *args]
        return super().parse_args(ctx, args)


demos_app = typer.Typer(
    cls=DemosGroup,
    help="Record demonstrations: disco demos TASK [--episodes N] [--format npz|lerobot] "
    "[--out PATH], short for disco demos record TASK ... (whose --help lists every option).",
    no_args_is_help=True,
    subcommand_metavar="TASK [OPTIONS] | COMMAND [ARGS]...",
)
app.add_typer(demos_app, name="demos")
DEMO_FORMATS = ("npz", "lerobot")


@demos_app.command("record")
def demos_record(
    task: Annotated[str, typer.Argument(help="intersection | block-choice | drawers")],
    episodes: Annotated[
        int | None, typer.Option(help="default: the task's demo_episodes (sim/tasks.py)")
    ] = None,
    seed: Annotated[int, typer.Option(help="seed of the first episode")] = 0,
    out: Annotated[
        Path | None,
        typer.Option(help="output .npz file, or LeRobot directory (default demos/TASK[.npz])"),
    ] = None,
    noise: Annotated[
        float | None,
        typer.Option(
            help="std of Gaussian noise on the executed action (label unchanged; default: the "
            "task's demo_noise)"
        ),
    ] = None,
    format_: Annotated[
        str,
        typer.Option("--format", help="npz (one file) | lerobot (a LeRobotDataset v3.0 directory)"),
    ] = "npz",
    set_: Annotated[
        str | None,
        typer.Option(
            "--set",
            help="write into a new demo set of this name in the database (--db) instead of a file",
        ),
    ] = None,
    db: DbOption = None,
) -> None:
    """Record scripted-expert demonstrations (goals balanced) into one .npz file, a LeRobot
    dataset, or a demo set in the database (--set)."""
    _check_task(task)
    if format_ not in DEMO_FORMATS:
        raise CliError(f"unknown format {format_!r}; expected one of {list(DEMO_FORMATS)}")
    from sim.recording import record_demos

    if set_ is not None:
        if out is not None:
            raise CliError("give --set or --out, not both")
        from study.db import open_database
        from study.demo_sets import import_demos

        engine = open_database(db)
        result = record_demos(task, episodes=episodes, seed=seed, noise=noise)
        set_id = import_demos(engine, result, set_, source="expert")
        typer.echo(
            f"wrote {result.n_episodes} episodes ({len(result.obs)} frames, "
            f"{result.meta['attempts']} attempts) to demo set {set_id} ({set_})"
        )
        return
    lerobot = format_ == "lerobot"
    path = out or Path("demos") / (task if lerobot else f"{task}.npz")
    if lerobot:
        _check_empty_dir(path)
    else:
        _check_writable(path)
    result = record_demos(task, episodes=episodes, seed=seed, noise=noise)
    if lerobot:
        from sim.lerobot import write_lerobot

        write_lerobot(result, path)
    else:
        result.save(path)
    typer.echo(
        f"wrote {result.n_episodes} episodes ({len(result.obs)} frames, "
        f"{result.meta['attempts']} attempts) to {path}"
    )


@demos_app.command("list")
def demos_list(
    db: DbOption = None,
) -> None:
    """The demo sets in the database with their progress (one JSON object per line)."""
    from study.db import open_database
    from study.demo_sets import list_sets

    for info in list_sets(open_database(db)):
        typer.echo(json.dumps(info.as_dict()))


@demos_app.command("export")
def demos_export(
    set_ref: Annotated[str, typer.Argument(metavar="SET", help="the demo set's id or name")],
    out: Annotated[Path, typer.Option(help="the .npz file, or the LeRobot dataset directory")],
    format_: Annotated[
        str,
        typer.Option("--format", help="lerobot (a LeRobotDataset v3.0 directory) | npz"),
    ] = "lerobot",
    db: DbOption = None,
) -> None:
    """Write a demo set's kept episodes as a LeRobot dataset or one .npz file."""
    if format_ not in DEMO_FORMATS:
        raise CliError(f"unknown format {format_!r}; expected one of {list(DEMO_FORMATS)}")
    from study.db import open_database
    from study.demo_sets import resolve_set, set_to_demos

    engine = open_database(db)
    demos = set_to_demos(engine, resolve_set(engine, set_ref))
    if format_ == "lerobot":
        from sim.lerobot import write_lerobot

        _check_empty_dir(out)
        write_lerobot(demos, out)
    else:
        _check_writable(out)
        demos.save(out)
    typer.echo(f"wrote {demos.n_episodes} episodes ({len(demos.obs)} frames) to {out}")


@demos_app.command("import")
def demos_import(
    path: Annotated[Path, typer.Argument(help="a LeRobot dataset directory or a .npz file")],
    name: Annotated[
        str | None, typer.Option(help="the new set's name (default: the path's)")
    ] = None,
    task: Annotated[
        str | None, typer.Option(help="the task (needed for a dataset that does not say)")
    ] = None,
    db: DbOption = None,
) -> None:
    """Bring demonstrations in as a new demo set (every episode kept)."""
    if task is not None:
        _check_task(task)
    from sim.demos import load_any
    from study.db import open_database
    from study.demo_sets import import_demos

    demos = load_any(path, task)
    engine = open_database(db)
    set_name = name or path.resolve().name.removesuffix(".npz")
    set_id = import_demos(engine, demos, set_name)
    typer.echo(json.dumps({"set_id": set_id, "name": set_name, "episodes": demos.n_episodes}))


def _check_empty_dir(path: Path) -> None:
    """``path`` can become a dataset directory: missing (its parent writable) or empty."""
    if path.exists() and not path.is_dir():
        raise CliError(f"{path} exists and is not a directory")
    if path.is_dir() and any(path.iterdir()):
        raise CliError(f"{path} is not empty: a LeRobot dataset goes into a new or empty directory")
    _check_writable(path / "x")


def _check_writable(path: Path) -> None:
    parent = path.parent if str(path.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CliError(f"cannot create {parent}: {exc.strerror}") from None
    if path.is_dir():
        raise CliError(f"{path} is a directory")
    import os

    if not os.access(parent, os.W_OK):
        raise CliError(f"cannot write to {parent}")


@app.command()
def evaluate(
    task: Annotated[str, typer.Argument(help="intersection | block-choice | drawers")],
    copilot: Annotated[str, typer.Option(help=choices(COPILOT_KINDS))] = "none",
    pilot: PilotOption = "corrupted",
    pilot_set: PilotSetOption = None,
    episodes: Annotated[int, typer.Option(help="episodes per repeat")] = 50,
    repeats: Annotated[int, typer.Option(help="independent repeats")] = 1,
    seed: Annotated[int, typer.Option()] = 0,
    gamma: Annotated[float | None, typer.Option(help="diffusion ratio γ (default: preset)")] = None,
    rho: Annotated[
        float | None, typer.Option(help="inpainting ratio ρ (DiSCo; default: preset)")
    ] = None,
    beta: Annotated[
        float | None, typer.Option(help="blending ratio β (1 = user only; default: preset)")
    ] = None,
    seeding: Annotated[
        str | None, typer.Option(help=f"{choices(SEEDINGS)} (DiSCo; default: preset)")
    ] = None,
    delay: Annotated[
        int | None, typer.Option(help="virtual-clock inference delay D in frames (DiSCo)")
    ] = None,
    replan: Annotated[
        int | None, typer.Option(help="frames between plan requests (DiSCo; default: preset)")
    ] = None,
    checkpoint: Annotated[
        Path | None, typer.Option(help="policy checkpoint (default: the shipped one)")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    db: DbOption = None,
) -> None:
    """Surrogate pilots drive the task through a copilot; prints success / failure rates."""
    _check_task(task)
    pilot_cfg = cli_pilot(pilot, task, pilot_set, db)
    from study.evaluation import copilot_config
    from study.evaluation import evaluate as run_evaluation

    config = copilot_config(
        task,
        copilot,
        gamma=gamma,
        rho=rho,
        beta=beta,
        seeding=seeding,
        inference_delay=delay,
        replan_interval=replan,
    )
    result = run_evaluation(
        task,
        pilot=pilot_cfg,
        episodes=episodes,
        repeats=repeats,
        seed=seed,
        copilot=config,
        checkpoint=checkpoint,
        progress=not as_json,
    )
    _emit(result, as_json)


@app.command()
def train(
    task: Annotated[str, typer.Argument(help="intersection | block-choice | drawers")],
    policy: Annotated[str, typer.Option(help="diffusion | state-based")] = "diffusion",
    demos: Annotated[
        str | None,
        typer.Option(
            help="a demo file or dataset folder (default demos/TASK.npz, else demos/TASK), or a "
            "demo set of the database (--db) by id or name"
        ),
    ] = None,
    steps: Annotated[
        int | None,
        typer.Option(
            help="optimizer steps (default: 20000 from a file; the task's shipped recipe from "
            "a demo set)"
        ),
    ] = None,
    seed: Annotated[int, typer.Option()] = 0,
    out: Annotated[
        Path | None,
        typer.Option(
            help="checkpoint file or folder (default: the shipped folder from a file; the jobs "
            "folder from a demo set)"
        ),
    ] = None,
    set_: Annotated[
        list[str] | None,
        typer.Option("--set", help="config override key=value, e.g. down_dims=32,64"),
    ] = None,
    threads: Annotated[int | None, typer.Option(help="torch threads")] = None,
    db: DbOption = None,
    register: Annotated[
        bool, typer.Option("--register", help="register the result in the checkpoint registry")
    ] = False,
) -> None:
    """Train a diffusion policy (DiSCo) or a one-step policy (State-Based) from demos: a file
    or dataset folder, or a demo set of the database (then the task's shipped recipe — steps,
    prediction type — is the default, as for a training job)."""
    _check_task(task)
    overrides = _parse_overrides(set_ or [])
    source = demos or str(_default_demos(task))
    if Path(source).exists() or demos is None:
        path = _train_file(task, policy, Path(source), steps, seed, out, overrides, threads)
        ref = None
    else:
        path, ref = _train_set(task, policy, source, steps, seed, out, overrides, threads, db)
    typer.echo(f"wrote {path}")
    if register:
        from study.db import open_database
        from study.set_training import registry_register

        checkpoint_id = registry_register()(
            open_database(db),
            path,
            name=path.stem,
            source="trained",
            dataset=ref or str(Path(source).resolve()),
            confine=False,  # this command's own output, copied into the registry folder
        )
        typer.echo(f"registered as checkpoint {checkpoint_id}")


def _train_target(out: Path) -> Path:
    if out.suffix != ".pt":
        _check_writable(out / "x.pt")
    else:
        _check_writable(out)
    return out


def _train_file(
    task: str,
    policy: str,
    demos_path: Path,
    steps: int | None,
    seed: int,
    out: Path | None,
    overrides: dict[str, Any],
    threads: int | None,
) -> Path:
    """``disco train`` from a demo file (the behaviour before demo sets: 20000 steps and the
    config defaults unless told otherwise)."""
    from policies.checkpoint import SHIPPED_DIR
    from policies.training import train_task

    target = _train_target(out or SHIPPED_DIR)
    return train_task(
        task,
        policy,
        demos_path,
        20000 if steps is None else steps,
        seed,
        target,
        overrides,
        threads=threads,
    )


def _train_set(
    task: str,
    policy: str,
    ref: str,
    steps: int | None,
    seed: int,
    out: Path | None,
    overrides: dict[str, Any],
    threads: int | None,
    db: str | None,
) -> tuple[Path, str]:
    """``disco train`` from a demo set of the database: its checkpoint and ``set:<id>``."""
    from study.db import database_url, open_database
    from study.errors import NotFoundError
    from study.set_training import set_recipe, train_from_set
    from study.training_jobs import jobs_dir_for

    url = database_url(db)
    if "/" in ref or ref.endswith(".npz"):
        raise CliError(f"--demos {ref}: no such demo file or folder")
    if url.startswith("sqlite:///"):
        db_file = Path(url[len("sqlite:///") :].split("?", 1)[0])
        if not db_file.exists():
            raise CliError(
                f"--demos {ref}: no such demo file or folder, and no database at {db_file} to "
                "find a demo set in (give --db)"
            )
    engine = open_database(url)
    try:
        set_id, recipe = set_recipe(
            engine, task, ref, policy=policy, steps=steps, seed=seed, overrides=overrides
        )
    except NotFoundError:
        shown = engine.url.render_as_string(hide_password=True)
        raise CliError(
            f"--demos {ref}: no such demo file or folder, and no demo set of that id or name in "
            f"{shown}"
        ) from None
    target = out or jobs_dir_for(url) / "trained"
    if target.suffix != ".pt":
        target = target / f"{task}-{policy}-set{set_id}.pt"
    _check_writable(target)
    return train_from_set(engine, task, set_id, recipe, target, threads=threads), f"set:{set_id}"


def _default_demos(task: str) -> Path:
    """``demos/TASK.npz``, or the LeRobot directory ``demos/TASK`` where only that exists."""
    npz, folder = Path("demos") / f"{task}.npz", Path("demos") / task
    return folder if folder.is_dir() and not npz.exists() else npz


def _parse_overrides(items: list[str]) -> dict[str, Any]:
    """``key=value`` pairs; values parse as int, float, bool or comma-separated int tuples."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise CliError(f"--set expects key=value, got {item!r}")
        out[key.strip()] = _parse_value(raw.strip())
    return out


def _parse_value(raw: str) -> Any:
    if raw.lower() in ("true", "false"):
        return raw.lower() == "true"
    if "," in raw:
        return tuple(_parse_value(part) for part in raw.split(",") if part)
    for cast in (int, float):
        try:
            return cast(raw)
        except ValueError:
            pass
    return raw


@bench_app.command("copilot")
def bench_copilot(
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    threads: Annotated[int, typer.Option(help="torch threads")] = 2,
    plans: Annotated[int, typer.Option(help="plans timed per setting")] = 100,
) -> None:
    """Copilot latency (DiSCo plan, State-Based step), FLOPs, peer ratio and peak RSS."""
    from policies.bench import bench_copilot as run

    _emit(run(threads=threads, n_plans=plans), as_json)


@bench_app.command("training")
def bench_training(
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    task: Annotated[str, typer.Option(help="intersection | block-choice | drawers")] = (
        "intersection"
    ),
    pauses: Annotated[int, typer.Option(help="times a trial goes live")] = 10,
    episodes: Annotated[int, typer.Option(help="scripted-expert episodes in the demo set")] = 20,
) -> None:
    """A training job yielding to live trials: time from a trial going live to the job standing
    still, and its time per optimizer step (the task's shipped recipe, idle priority)."""
    _check_task(task)
    from app.bench_training import bench_training as run

    _emit(run(task, pauses=pauses, episodes=episodes, progress=not as_json), as_json)


@bench_app.command("sim")
def bench_sim(
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    vehicles: Annotated[int, typer.Option(help="batched cars for the intersection")] = 500,
    seconds: Annotated[float, typer.Option(help="simulated seconds per Panda task")] = 20.0,
) -> None:
    """Simulation speed: intersection vehicle-steps/s and Panda real-time factors (one core)."""
    from sim.bench import bench_sim as run

    _emit(run(vehicles=vehicles, panda_seconds=seconds), as_json)


@bench_app.command("web")
def bench_web(
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    seconds: Annotated[float, typer.Option(help="seconds of live trial measured")] = 20.0,
    copilot: Annotated[
        str, typer.Option(help=f"the trial's copilot: {choices(COPILOT_KINDS, ', ')}")
    ] = "none",
    loop_process: Annotated[
        bool, typer.Option(help="serve with --loop-process (default) or --no-loop-process")
    ] = True,
    participants: Annotated[
        int,
        typer.Option(
            help="live sessions at once; more than 1 (or --no-browser): headless "
            "protocol-level participants, one JSON object per session"
        ),
    ] = 1,
    browser: Annotated[
        bool | None,
        typer.Option(
            help="participant 1 is a real headless Chromium (default: only with --participants 1)"
        ),
    ] = None,
    loop_priority: Annotated[
        int | None,
        typer.Option(
            min=0, max=99, help="serve with --loop-priority (0: normal priority, short slice)"
        ),
    ] = None,
    training_job: Annotated[
        str,
        typer.Option(
            help="none | yield: a training job runs beside the session and pauses during the "
            "trial (the server's default) | run: it trains through the trial at idle priority "
            "(serve --no-training-pause); one browser participant only"
        ),
    ] = "none",
    task: Annotated[
        str,
        typer.Option(
            help="the study's task (one browser participant): intersection | block-choice | drawers"
        ),
    ] = "intersection",
    update_hz: Annotated[
        float | None,
        typer.Option(
            help="the study's [view] update_hz (one browser participant; default: the config's)"
        ),
    ] = None,
) -> None:
    """The study app under live sessions: input Hz, scene updates/s, loop jitter, memory, CPU."""
    with_browser = participants == 1 if browser is None else browser
    if training_job != "none" and not (participants == 1 and with_browser):
        raise CliError("--training-job runs with one browser participant (--participants 1)")
    if participants == 1 and with_browser:
        from app.bench_web import bench_web as run

        out = run(
            seconds=seconds,
            progress=not as_json,
            copilot=copilot,
            loop_process=loop_process,
            loop_priority=loop_priority,
            training_job=training_job,
            task=task,
            update_hz=update_hz,
        )
    else:
        if task != "intersection" or update_hz is not None:
            raise CliError("--task and --update-hz run with one browser participant")
        from app.bench_load import bench_load

        out = bench_load(
            participants,
            seconds=seconds,
            copilot=copilot,
            loop_process=loop_process,
            loop_priority=loop_priority,
            browser=with_browser,
            progress=not as_json,
        )
    _emit(out, as_json)


@bench_app.command("demos")
def bench_demos(
    task: Annotated[str, typer.Argument(help="intersection | block-choice | drawers")],
    episodes_per_goal: Annotated[int, typer.Option(min=1, help="kept episodes per goal")] = 5,
    demonstrators: Annotated[
        int, typer.Option(min=1, max=8, help="browser pages recording at once")
    ] = 2,
    noise: Annotated[
        float | None,
        typer.Option(help="executed-action noise of the set (default: the task's demo_noise)"),
    ] = None,
    seed: Annotated[int, typer.Option(help="seed of the set's first start")] = 0,
    db: Annotated[
        str, typer.Option("--db", help="SQLAlchemy URL of the database the set is written to")
    ] = "sqlite:///./bench-demos.db",
    name: Annotated[str | None, typer.Option(help="the set's name")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
) -> None:
    """Record a demo set through the browser, the scripted expert driving each page's gamepad:
    the time it takes and what was kept (the set stays in --db for `disco train --demos`)."""
    _check_task(task)
    import os

    from app.bench_demos import BenchDemosError, record_demos_in_browser
    from sim.tasks import task_spec
    from study.demo_sets import DemoSetError

    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)  # the viewers' banners (and anything else the run prints) go to stderr
    try:
        out = record_demos_in_browser(
            task,
            episodes_per_goal=episodes_per_goal,
            demonstrators=demonstrators,
            noise=task_spec(task).demo_noise if noise is None else noise,
            seed=seed,
            database_url=db,
            set_name=name,
        )
    except (BenchDemosError, DemoSetError) as exc:
        raise CliError(str(exc)) from None
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
    _emit(out.as_dict(), as_json)


def _checkpoints(diffusion: Path | None, state_based: Path | None) -> dict[str, Any]:
    return {"diffusion": diffusion, "state-based": state_based}


def _tick_bar(total: int, desc: str, enabled: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, disable=not enabled, leave=False)


def _report_failures(failures: list[dict[str, Any]]) -> None:
    for f in failures:
        typer.echo(f"failed: {f['params']}: {f['error']}", err=True)
    if failures:
        raise typer.Exit(1)


@app.command()
def compare(
    task: Annotated[str, typer.Argument(help="intersection | block-choice | drawers")],
    episodes: Annotated[int, typer.Option(help="episodes per repeat")] = 50,
    repeats: Annotated[int, typer.Option(help="repeats per condition (the test's samples)")] = 10,
    pilot: PilotOption = "corrupted",
    pilot_set: PilotSetOption = None,
    seed: Annotated[int, typer.Option(help="seed of the episode seeds (stored in the output)")] = 0,
    checkpoint: Annotated[
        Path | None, typer.Option(help="DiSCo diffusion checkpoint (default: the shipped one)")
    ] = None,
    state_based_checkpoint: Annotated[
        Path | None, typer.Option(help="State-Based checkpoint (default: the shipped one)")
    ] = None,
    test: Annotated[
        str, typer.Option(help="mannwhitney (tie-corrected) | ranksums (the paper's scipy call)")
    ] = "mannwhitney",
    alpha: Annotated[float, typer.Option(help="significance level")] = 0.01,
    workers: Annotated[
        int | None, typer.Option(help="local worker processes (default: one per core)")
    ] = None,
    ray_address: Annotated[
        str | None, typer.Option(help="run the conditions as Ray tasks on this cluster")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    out: Annotated[
        Path | None, typer.Option(help="folder for compare.md / .csv / _tests.csv / .json")
    ] = None,
    db: DbOption = None,
) -> None:
    """No Copilot vs State-Based vs DiSCo at the paper's settings: table + rank tests."""
    from study.simeval.compare import compare as run_compare
    from study.simeval.compare import to_markdown, write_outputs
    from study.simeval.conditions import check_counts, check_pilot, check_task, paper_conditions

    task = check_task(task)
    pilot_cfg = check_pilot(cli_pilot(pilot, task, pilot_set, db), task)
    check_counts(episodes, repeats)
    if out is not None:
        _check_writable(out / "compare.md")
    conditions = paper_conditions(task)
    bar = _tick_bar(len(conditions), "conditions", not as_json)
    try:
        result = run_compare(
            task,
            pilot_cfg,
            episodes,
            repeats,
            seed,
            conditions=conditions,
            checkpoints=_checkpoints(checkpoint, state_based_checkpoint),
            test=test,
            alpha=alpha,
            workers=workers,
            ray_address=ray_address,
            progress=lambda: bar.update(1),
        )
    finally:
        bar.close()
    if out is not None:
        paths = write_outputs(result, out)
        if not as_json:
            typer.echo("wrote " + ", ".join(str(p) for p in paths), err=True)
    if as_json:
        typer.echo(json.dumps(result, indent=2, ensure_ascii=False, default=_json_default))
    else:
        typer.echo(to_markdown(result), nl=False)
    _report_failures(result["failures"])


@app.command()
def sweep(
    task: Annotated[str, typer.Argument(help="intersection | block-choice | drawers")],
    out: Annotated[Path, typer.Option(help="folder for the grid (rerun to resume)")],
    gammas: Annotated[str, typer.Option(help="comma-separated γ values in [0, 1]")],
    rhos: Annotated[str, typer.Option(help="comma-separated ρ values in [0, 1]")],
    episodes: Annotated[int, typer.Option(help="episodes per repeat")] = 50,
    repeats: Annotated[int, typer.Option(help="repeats per cell")] = 10,
    pilot: PilotOption = "corrupted",
    pilot_set: PilotSetOption = None,
    seed: Annotated[int, typer.Option(help="seed of the episode seeds (every cell the same)")] = 0,
    beta: Annotated[float | None, typer.Option(help="blending ratio β (default: preset)")] = None,
    seedings: Annotated[
        str | None,
        typer.Option(
            help=f"{choices(SEEDINGS, ',')} (default: the task's compared seedings: both on "
            "the arm tasks, user on the car)"
        ),
    ] = None,
    checkpoint: Annotated[
        Path | None, typer.Option(help="diffusion checkpoint (default: the shipped one)")
    ] = None,
    workers: Annotated[
        int | None, typer.Option(help="local worker processes (default: one per core)")
    ] = None,
    ray_address: Annotated[
        str | None, typer.Option(help="run the cells as Ray tasks on this cluster")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    db: DbOption = None,
) -> None:
    """DiSCo over a γ × ρ grid: cells.csv + heatmap.png (resumable: rerun the same command)."""
    from study.simeval.sweep import SweepSpec, parse_list
    from study.simeval.sweep import sweep as run_sweep

    spec = SweepSpec(
        task,
        tuple(parse_list(gammas, "gammas")),
        tuple(parse_list(rhos, "rhos")),
        pilot=cli_pilot(pilot, task, pilot_set, db),
        episodes=episodes,
        repeats=repeats,
        seed=seed,
        beta=beta,
        seedings=None if seedings is None else tuple(s.strip() for s in seedings.split(",")),
        checkpoint=None if checkpoint is None else str(checkpoint),
    )
    _check_writable(out / "cells.csv")
    bar = _tick_bar(0, "cells", not as_json)

    def started(todo: int, done: int) -> None:
        bar.total = todo
        bar.refresh()
        if done and not as_json:
            typer.echo(f"resuming: {done} cells already in {out}, {todo} to run", err=True)

    try:
        result = run_sweep(
            spec,
            out,
            workers=workers,
            ray_address=ray_address,
            progress=lambda: bar.update(1),
            on_start=started,
            on_retry=lambda r: typer.echo(
                f"retrying: {r['params']} (try {r['attempt']}): {r['error']}", err=True
            ),
        )
    finally:
        bar.close()
    _emit(result, as_json)
    _report_failures(result["failures"])


@app.command()
def power(
    participants: Annotated[
        str, typer.Option(help="comma-separated participant counts, e.g. 6,10,16,24")
    ],
    pilot: PilotOption,
    config: Annotated[
        Path | None, typer.Option("--config", help="study config (.toml or .json)")
    ] = None,
    study: Annotated[int | None, typer.Option("--study", help="a stored study's id")] = None,
    pilot_set: PilotSetOption = None,
    sims: Annotated[int, typer.Option(help="simulated datasets per participant count")] = 200,
    pool: Annotated[
        int | None, typer.Option(help="simulated participants (default: 2 × the most)")
    ] = None,
    alpha: Annotated[float, typer.Option(help="significance level")] = 0.01,
    test: Annotated[
        str, typer.Option(help="mannwhitney (tie-corrected) | ranksums (the paper's scipy call)")
    ] = "mannwhitney",
    seed: Annotated[int, typer.Option(help="seed of every seed (stored in the output)")] = 0,
    common_seeds: Annotated[
        bool,
        typer.Option(
            "--common-seeds", help="the same episode seeds in every condition (default: not)"
        ),
    ] = False,
    workers: Annotated[
        int | None, typer.Option(help="local worker processes (default: one per core)")
    ] = None,
    ray_address: Annotated[
        str | None, typer.Option(help="simulate the pool as Ray tasks on this cluster")
    ] = None,
    out: Annotated[
        Path | None, typer.Option(help="folder for power.png / .csv / .json / .md + the pool")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    db: DbOption = None,
) -> None:
    """Simulated power of a study before recruiting (docs/evaluation.md): per measure and
    comparison, P(p < α) against the number of participants."""
    from study.simeval import power as pw

    counts = pw.parse_participants(participants)
    settings = pw.PowerSettings(counts, sims, pool, alpha, test, seed, common_seeds)
    from study.pilots import parse_pilot_sets

    parse_pilot_sets(pilot_set)  # a typo fails before the checkpoints load
    plan = pw.load_plan(config, study, db)
    pilot_cfg = cli_pilot(pilot, plan.task, pilot_set, db)
    if out is not None:
        _check_writable(out / "power.json")
    bar = _tick_bar(0, "pool", not as_json)

    def stage(name: str, total: int) -> None:
        bar.reset(total)
        bar.set_description(name)

    try:
        result, table = pw.power(
            plan,
            pilot_cfg,
            settings,
            workers=workers,
            ray_address=ray_address,
            on_stage=stage,
            progress=lambda: bar.update(1),
        )
    finally:
        bar.close()
    if out is not None and not result["failures"]:
        paths = pw.write_outputs(result, table, out)
        if not as_json:
            typer.echo("wrote " + ", ".join(str(p) for p in paths), err=True)
    if as_json:
        typer.echo(json.dumps(result, indent=2, ensure_ascii=False, default=_json_default))
    else:
        typer.echo(pw.to_markdown(result), nl=False)
    _report_failures(result["failures"])


@app.command("plot-trajectories")
def plot_trajectories(
    task: Annotated[str, typer.Argument(help="intersection | block-choice | drawers")],
    out: Annotated[Path, typer.Option(help="PNG file to write")],
    episodes: Annotated[int, typer.Option(help="episodes per condition")] = 10,
    pilot: PilotOption = "corrupted",
    pilot_set: PilotSetOption = None,
    seed: Annotated[int, typer.Option()] = 0,
    goal: Annotated[
        str | None,
        typer.Option(help="goal of every episode, or 'all' (default: left / all on the arm)"),
    ] = None,
    checkpoint: Annotated[
        Path | None, typer.Option(help="DiSCo diffusion checkpoint (default: the shipped one)")
    ] = None,
    state_based_checkpoint: Annotated[
        Path | None, typer.Option(help="State-Based checkpoint (default: the shipped one)")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    db: DbOption = None,
) -> None:
    """Sample paths per condition coloured by outcome (car: Fig. 3b; arm, top-down: Fig. 4c)."""
    from study.simeval.trajplot import plot_trajectories as run_plot

    _check_writable(out)
    result = run_plot(
        task,
        out,
        pilot=cli_pilot(pilot, task, pilot_set, db),
        episodes=episodes,
        seed=seed,
        goal="default" if goal is None else (None if goal == "all" else goal),
        checkpoints=_checkpoints(checkpoint, state_based_checkpoint),
    )
    _emit(result, as_json)


@bench_app.command("sweep")
def bench_sweep(
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    task: Annotated[str, typer.Option(help="intersection | block-choice | drawers")] = (
        "intersection"
    ),
    sizes: Annotated[str, typer.Option(help="batch sizes (episodes stepped together)")] = "50,500",
    checkpoint: Annotated[
        Path | None, typer.Option(help="diffusion checkpoint (default: shipped, else random)")
    ] = None,
) -> None:
    """Rollout episodes/s at N = 50 and 500, FLOPs per episode, fraction of the matmul bound."""
    from study.simeval.bench import bench_sweep as run

    try:
        ns = tuple(int(x) for x in sizes.split(",") if x.strip())
    except ValueError:
        raise CliError(f"--sizes must be comma-separated integers, got {sizes!r}") from None
    _emit(run(task, ns, checkpoint=checkpoint), as_json)


@app.command()
def serve(
    host: Annotated[str, typer.Option(help="address to listen on")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="port of the pages, the API and the input")] = 8000,
    view_port: Annotated[
        int | None,
        typer.Option(help="port of the 3-D views (default PORT+1; 0 = the same port)"),
    ] = None,
    public_view_port: Annotated[
        int | None,
        typer.Option(
            min=1,
            max=65535,
            help="the port browsers reach the 3-D views on, where a reverse proxy listens on "
            "another port than --view-port (docs/deployment.md)",
        ),
    ] = None,
    db: DbOption = None,
    demo: Annotated[
        bool, typer.Option(help="create a demo study per task on an empty database")
    ] = True,
    loop_process: Annotated[
        bool,
        typer.Option(
            help="run each trial's 10 Hz control loop in its own process, at real-time "
            "priority where allowed (--no-loop-process: on a thread of the server)"
        ),
    ] = True,
    loop_priority: Annotated[
        int | None,
        typer.Option(
            min=0,
            max=99,
            help="SCHED_FIFO priority of that loop (default 10; needs root, CAP_SYS_NICE or an "
            "rtprio limit; else, and with 0, it runs at normal priority with the kernel's "
            "shortest slice)",
        ),
    ] = None,
    forwarded_allow_ips: Annotated[
        str | None,
        typer.Option(
            help="comma-separated addresses or networks of reverse proxies whose "
            "X-Forwarded-For / X-Forwarded-Proto are trusted (default: none; the socket's peer "
            "is the client)",
        ),
    ] = None,
    max_live: Annotated[
        int | None,
        typer.Option(
            min=0,
            help="participants whose trials run at once; who presses Start beyond that waits in "
            "a queue and starts by itself (default: derived from this machine's cores and "
            "memory, see docs/experimenter.md; 0 = no limit)",
        ),
    ] = None,
    slot_idle: Annotated[
        float | None,
        typer.Option(
            min=0.001,
            help="seconds a participant between trials (on a questionnaire, away) keeps their "
            f"slot while others wait (default {IDLE_RELEASE_S:g})",
        ),
    ] = None,
    training_jobs: Annotated[
        bool,
        typer.Option(
            help="run the queued training jobs here, one at a time in a low-priority process, "
            "paused while a trial is live (--no-training-jobs: leave them to another server)"
        ),
    ] = True,
    training_pause: Annotated[
        bool,
        typer.Option(
            help="a training job pauses while any trial is counting down or running "
            "(--no-training-pause: it keeps training at idle priority; for measurements)"
        ),
    ] = True,
    tls: Annotated[
        str | None,
        typer.Option(
            metavar="self-signed",
            help="self-signed: HTTPS with a local CA and a certificate for this machine's names "
            "and addresses, made on first start beside the database (DISCO_TLS_DIR); trust the "
            "printed CA file on the participant PCs (docs/deployment.md)",
        ),
    ] = None,
    tls_cert: Annotated[
        Path | None,
        typer.Option(help="HTTPS with this PEM certificate (chain) on every port; with --tls-key"),
    ] = None,
    tls_key: Annotated[
        Path | None, typer.Option(help="the unencrypted PEM key of --tls-cert")
    ] = None,
    tls_regenerate: Annotated[
        bool,
        typer.Option(
            "--tls-regenerate",
            help="with --tls self-signed: where the server certificate no longer covers this "
            "machine's names (or has expired), issue a new one from the same CA in its place",
        ),
    ] = False,
) -> None:
    """Run the study web app: participant pages, admin pages, API, 3-D views (one server
    process; each live trial's control loop in a child process of it)."""
    import logging

    from app.server import ServerSettings
    from app.server import serve as run_server

    if tls not in (None, "self-signed"):
        raise CliError(f"--tls takes self-signed (or use --tls-cert/--tls-key), got {tls!r}")
    logging.basicConfig(
        level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    settings = ServerSettings(
        host=host,
        port=port,
        view_port=view_port,
        public_view_port=public_view_port,
        database_url=db,
        demo_studies=demo,
        loop_process=loop_process,
        forwarded_allow_ips=forwarded_allow_ips,
        max_live=max_live,
        training_jobs=training_jobs,
        training_pause=training_pause,
        tls_self_signed=tls == "self-signed",
        tls_cert=tls_cert,
        tls_key=tls_key,
        tls_regenerate=tls_regenerate,
        **({} if loop_priority is None else {"loop_priority": loop_priority}),
        **({} if slot_idle is None else {"slot_idle_s": slot_idle}),
    )
    run_server(settings, echo=typer.echo)


def _register_commands() -> None:
    from analysis.cli import analyze
    from study.cli import register as register_study_commands

    app.command("analyze", help="The paper's statistics tables from the long table.")(analyze)
    register_study_commands(app)


def _register_database_loader() -> None:
    from analysis.load import register_database_loader
    from study.export import database_loader

    register_database_loader(database_loader)


_register_commands()


def main(argv: list[str] | None = None) -> None:
    """Entry point of the ``disco`` console script."""
    try:
        _register_database_loader()
        app(args=argv)  # usage errors: typer prints them and exits with code 2
    except (CliError, ValueError, OSError) as exc:
        typer.echo(f"error: {exc}", err=True)
        sys.exit(2)


if __name__ == "__main__":
    main()
