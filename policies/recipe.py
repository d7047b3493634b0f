"""A training run's recipe: policy, steps, seed, config overrides and how often its state is
saved — the task's shipped recipe (:class:`sim.tasks.TrainingRecipe`) unless told otherwise,
checked in full before anything runs.

What a background training job stores (``TrainingJob.recipe``) and what ``disco train`` from a
demo set uses; the experimenter's form offers the network sizes of :data:`NETWORK_SIZES`.
Importing this needs no torch (the web server checks a form with it).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

from policies.diffusion.configuration import POLICY_KINDS, ConfigError, DiffusionConfig
from sim.tasks import task_spec

MAX_STEPS = 1_000_000
MAX_SEED = 2**31 - 1
SAVE_EVERY = 500
"""Steps between two saves of a job's resumable state: a crash loses at most this many (on one
core a few minutes of the shipped networks' training), while a save (weights, EMA and optimizer
moments: a few MB) stays rare."""

NETWORK_SIZES: dict[str, dict[str, tuple[int, ...]]] = {
    "diffusion": {"small": (32, 64), "medium": (64, 128)},
    "state-based": {"small": (128,), "medium": (256,)},
}
"""U-Net widths (``down_dims``) the experimenter's form offers per policy: ``small`` is the
shipped network's, ``medium`` twice as wide (more parameters, slower steps)."""

_NOT_OVERRIDES = frozenset({"obs_dim", "action_dim", "kind"})
OVERRIDE_KEYS: tuple[str, ...] = tuple(
    f.name for f in fields(DiffusionConfig) if f.name not in _NOT_OVERRIDES
)
"""The config fields a recipe may change (every :class:`DiffusionConfig` field but the
dimensions, which come from the task, and the kind, which is the policy)."""


class RecipeError(ValueError):
    """A recipe that cannot run: the message names the value at fault."""


@dataclass(frozen=True)
class JobRecipe:
    """A checked training recipe (see the module docstring). ``overrides`` are the config fields
    that differ from :meth:`DiffusionConfig.for_kind`'s defaults, JSON-ready."""

    policy: str
    steps: int
    seed: int = 0
    overrides: dict[str, Any] = field(default_factory=dict)
    save_every: int = SAVE_EVERY

    def config(self, obs_dim: int, action_dim: int) -> DiffusionConfig:
        """The policy's config for these dimensions."""
        return DiffusionConfig.for_kind(self.policy, obs_dim, action_dim, **self.overrides)

    def as_dict(self) -> dict[str, Any]:
        """What ``TrainingJob.recipe`` stores (tuples as lists)."""
        return {
            "policy": self.policy,
            "steps": self.steps,
            "seed": self.seed,
            "overrides": {k: _plain(v) for k, v in self.overrides.items()},
            "save_every": self.save_every,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> JobRecipe:
        """The recipe a job stored (:meth:`as_dict`)."""
        return cls(
            policy=str(data["policy"]),
            steps=int(data["steps"]),
            seed=int(data.get("seed", 0)),
            overrides=dict(data.get("overrides") or {}),
            save_every=int(data.get("save_every", SAVE_EVERY)),
        )


def _plain(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def _whole(name: str, value: Any, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        try:
            if isinstance(value, bool) or float(value) != int(float(value)):
                raise ValueError
            value = int(float(value))
        except (TypeError, ValueError):
            raise RecipeError(f"{name} must be a whole number, got {value!r}") from None
    if not low <= value <= high:
        raise RecipeError(f"{name} must be {low} to {high}, got {value}")
    return int(value)


def resolve_recipe(
    task: str,
    policy: str = "diffusion",
    *,
    steps: int | None = None,
    seed: int = 0,
    overrides: dict[str, Any] | None = None,
    save_every: int | None = None,
) -> JobRecipe:
    """``task``'s shipped recipe for ``policy`` with the given changes (``steps`` None: the
    shipped steps; ``overrides`` on top of the shipped ones), every value checked: an unknown
    policy or override key, steps or seed out of range, a config value the network cannot take
    — each a :class:`RecipeError` saying which."""
    spec = task_spec(task)
    if policy not in POLICY_KINDS:
        raise RecipeError(f"unknown policy {policy!r}; expected one of {list(POLICY_KINDS)}")
    given = dict(overrides or {})
    unknown = sorted(set(given) - set(OVERRIDE_KEYS))
    if unknown:
        raise RecipeError(
            f"unknown override {', '.join(map(repr, unknown))}; the config fields are: "
            f"{', '.join(OVERRIDE_KEYS)}"
        )
    merged = {**spec.recipe.overrides(policy), **given}
    recipe = JobRecipe(
        policy=policy,
        steps=_whole("steps", spec.recipe.steps(policy) if steps is None else steps, 1, MAX_STEPS),
        seed=_whole("seed", seed, 0, MAX_SEED),
        overrides=merged,
        save_every=_whole(
            "save_every", SAVE_EVERY if save_every is None else save_every, 1, MAX_STEPS
        ),
    )
    try:
        config = recipe.config(spec.obs_dim, spec.action_dim)
    except (ConfigError, TypeError) as exc:
        raise RecipeError(f"the overrides do not make a valid {policy} network: {exc}") from None
    # JSON-ready values, as the config normalised them (e.g. a list of widths → a tuple)
    normal = {k: getattr(config, k) for k in merged}
    return JobRecipe(recipe.policy, recipe.steps, recipe.seed, normal, recipe.save_every)


def network_size(policy: str, name: str) -> tuple[int, ...]:
    """The ``down_dims`` of a named size (:data:`NETWORK_SIZES`), or of a free tuple such as
    ``"48,96"`` / ``"(48, 96)"``; :class:`RecipeError` for anything else."""
    sizes = NETWORK_SIZES.get(policy, {})
    if name in sizes:
        return sizes[name]
    text = name.strip().strip("()[]")
    try:
        dims = tuple(int(p) for p in text.replace(" ", "").split(",") if p)
    except ValueError:
        dims = ()
    if not dims or any(d < 1 or d > 4096 for d in dims):
        raise RecipeError(
            f"network size must be one of {', '.join(sizes)} or widths like 48,96 "
            f"(1 to 4096 each), got {name!r}"
        )
    return dims
