"""``disco train --demos SET``: training on a demo set of the database in the foreground, with
the recipe a training job would use (:func:`policies.recipe.resolve_recipe`: the task's shipped
recipe unless told otherwise, every value checked before anything runs), and optionally
registering the result in the checkpoint registry."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sqlalchemy.engine import Engine

from policies.recipe import JobRecipe, RecipeError, resolve_recipe
from study.training_jobs import TrainingJobError, check_set


def registry_register() -> Any:
    """:func:`study.registry.register_checkpoint` (what ``disco train --register`` calls)."""
    from study.registry import register_checkpoint

    return register_checkpoint


def set_recipe(
    engine: Engine,
    task: str,
    set_ref: str,
    *,
    policy: str = "diffusion",
    steps: int | None = None,
    seed: int = 0,
    overrides: dict[str, Any] | None = None,
) -> tuple[int, JobRecipe]:
    """The set's id and the checked recipe, as :func:`study.training_jobs.queue_training`
    checks them (:func:`study.training_jobs.check_set`)."""
    set_id, _ = check_set(engine, set_ref, task)
    try:
        recipe = resolve_recipe(task, policy, steps=steps, seed=seed, overrides=overrides)
    except RecipeError as exc:
        raise TrainingJobError(str(exc)) from None
    return set_id, recipe


def train_from_set(
    engine: Engine,
    task: str,
    set_id: int,
    recipe: JobRecipe,
    out: str | Path,
    *,
    progress: bool = True,
    threads: int | None = None,
) -> Path:
    """Train ``recipe`` on demo set ``set_id`` (its kept episodes as they are now) and write the
    checkpoint to ``out``; returns the path."""
    from policies.checkpoint import save_checkpoint
    from policies.training import Trainer
    from study.demo_sets import set_to_demos

    demos = set_to_demos(engine, set_id)
    config = recipe.config(int(demos.obs.shape[1]), int(demos.actions.shape[1]))
    trainer = Trainer(demos, config, recipe.steps, recipe.seed, threads=threads, task=task)
    ckpt = trainer.run(progress=progress)
    assert ckpt is not None  # no hook: nothing stops it
    ckpt.provenance["dataset"] = f"set:{set_id}"
    ckpt.provenance["recipe"] = recipe.as_dict()
    return save_checkpoint(out, ckpt)
