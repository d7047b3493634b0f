"""Every ``DISCO_*`` environment variable, read in one place.

:func:`get_settings` reads the environment afresh at each call (cheap), so a test that changes
the environment, or a child process started with another one, sees its own values. Nothing else
reads a ``DISCO_*`` variable; code that *sets* one for a child process names it with
:func:`env_name`. An empty variable counts as unset. A value that cannot be used raises
:class:`SettingsError` naming the variable, the value and what was expected.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, SecretStr, ValidationError, field_validator
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

ENV_PREFIX = "DISCO_"
DEFAULT_DATABASE_URL = "sqlite:///./disco.db"
DEFAULT_CHROMIUM = "/usr/bin/chromium"
REGISTRY_DIR_NAME = "disco-checkpoints"
TLS_DIR_NAME = "disco-tls"

FusedKernels = Literal["native", "portable", "off"]
_FUSED_WORDS: dict[str, FusedKernels] = {
    "1": "native",
    "native": "native",
    "true": "native",
    "yes": "native",
    "on": "native",
    "portable": "portable",
    "0": "off",
    "false": "off",
    "no": "off",
    "off": "off",
}


class SettingsError(ValueError):
    """A ``DISCO_*`` variable with a value that cannot be used."""


class Settings(BaseSettings):
    """The ``DISCO_*`` environment, one field per variable (``DISCO_`` + the field name)."""

    model_config = SettingsConfigDict(
        env_prefix=ENV_PREFIX, env_ignore_empty=True, extra="ignore", frozen=True
    )

    database_url: str = Field(
        default=DEFAULT_DATABASE_URL,
        description="SQLAlchemy URL of the study database (a command's --db wins).",
    )
    admin_password: SecretStr | None = Field(
        default=None,
        description="The admin password of the study app (else the stored hash, else a new one).",
    )
    admin_file: Path | None = Field(
        default=None,
        description=(
            "Where the admin password hash is kept (default: beside a SQLite database file, "
            "else in the working directory)."
        ),
    )
    jobs_dir: Path | None = Field(
        default=None,
        description=(
            "Folder of the training jobs' files (resumable state, trained checkpoints; default: "
            "disco-jobs/ beside a SQLite database file, else in the working directory)."
        ),
    )
    tls_dir: Path | None = Field(
        default=None,
        description=(
            "Folder of the certificates `disco serve --tls self-signed` makes (its local CA and "
            "server certificate; default: disco-tls/ beside a SQLite database file, else in "
            "the working directory)."
        ),
    )
    checkpoint_dir: Path | None = Field(
        default=None,
        description=(
            "Folder of <task>-<diffusion|state-based>.pt checkpoints used instead of the "
            "shipped ones."
        ),
    )
    registry_dir: Path | None = Field(
        default=None,
        description=(
            "The folder of registered checkpoint files (default: disco-checkpoints/ beside a "
            "SQLite database file, else in the working directory)."
        ),
    )
    fused_kernels: FusedKernels = Field(
        default="native",
        description=(
            "The fused C kernels of the diffusion engine: 1 (the best path this CPU has), "
            "portable (the plain C path), 0 (none: the TorchScript path)."
        ),
    )
    kernel_cache: Path | None = Field(
        default=None,
        description=(
            "Where compiled kernels are kept (default: $XDG_CACHE_HOME/disco-study/kernels)."
        ),
    )
    sim_kernels: bool = Field(
        default=True,
        description=(
            "The intersection simulator's C kernels: 1 (default) or 0 (numpy only; the same "
            "results, slower)."
        ),
    )
    runner_lease_s: float = Field(
        default=15.0,
        ge=1.0,
        description=(
            "Seconds a server's (or bot run's) lease on its running trials lasts unless renewed "
            "(renewed every fifth of it); another server recovers a dead one's trials after it."
        ),
    )
    test_chromium: str = Field(
        default=DEFAULT_CHROMIUM,
        description="The Chromium the browser tests and `disco bench web` drive.",
    )

    @field_validator("fused_kernels", mode="before")
    @classmethod
    def _fused_word(cls, value: Any) -> Any:
        if isinstance(value, str):
            word = _FUSED_WORDS.get(value.strip().lower())
            if word is None:
                raise ValueError("expected 1 (default), portable or 0")
            return word
        return value

    @field_validator("sim_kernels", mode="before")
    @classmethod
    def _sim_word(cls, value: Any) -> Any:
        if isinstance(value, str):
            word = _FUSED_WORDS.get(value.strip().lower())
            if word not in ("native", "off"):
                raise ValueError("expected 1 (default) or 0")
            return word == "native"
        return value


class _GivenSettings(Settings):
    """Settings read from a given mapping only (its values passed as keyword arguments)."""

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        return (init_settings,)


def env_name(field: str) -> str:
    """The environment variable of settings field ``field`` (``DISCO_DATABASE_URL`` ...)."""
    if field not in Settings.model_fields:
        raise KeyError(f"no setting {field!r}; have {sorted(Settings.model_fields)}")
    return ENV_PREFIX + field.upper()


def _error(exc: ValidationError) -> SettingsError:
    parts = []
    for err in exc.errors():
        name = env_name(str(err["loc"][0])) if err["loc"] else ENV_PREFIX + "*"
        msg = str(err["msg"]).removeprefix("Value error, ")
        parts.append(f"{name}={err.get('input')!r}: {msg}")
    return SettingsError("; ".join(parts))


def file_beside_database(database_url: str, name: str) -> Path:
    """``name`` in the folder of the SQLite database file of ``database_url``; in the working
    directory for any other database (PostgreSQL, an in-memory SQLite).

    Files that belong to one database — the admin password hash, the registered checkpoints —
    live beside its file, so two databases in two folders never share them."""
    prefix = "sqlite:///"
    if database_url.startswith(prefix):
        db_path = database_url[len(prefix) :].split("?", 1)[0]
        if db_path and db_path != ":memory:":
            return Path(db_path).expanduser().resolve().parent / name
    return Path.cwd() / name


def registry_dir_for(database_url: str | None = None, settings: Settings | None = None) -> Path:
    """The folder of registered checkpoint files of the database at ``database_url`` (default:
    the settings' ``database_url``): ``$DISCO_REGISTRY_DIR`` when set, else
    ``disco-checkpoints/`` beside a SQLite database file, else in the working directory.

    The one place that default is decided: the registry copies files there, and the checkpoint
    folders a study may name (``policies.checkpoint_paths.checkpoint_roots``) include it."""
    settings = settings or get_settings()
    if settings.registry_dir is not None:
        return settings.registry_dir.expanduser().resolve()
    return file_beside_database(database_url or settings.database_url, REGISTRY_DIR_NAME)


def tls_dir_for(database_url: str | None = None, settings: Settings | None = None) -> Path:
    """The folder of the self-signed TLS files of the database at ``database_url`` (default:
    the settings' ``database_url``): ``$DISCO_TLS_DIR`` when set, else ``disco-tls/`` beside a
    SQLite database file, else in the working directory (set it for PostgreSQL)."""
    settings = settings or get_settings()
    if settings.tls_dir is not None:
        return settings.tls_dir.expanduser().resolve()
    return file_beside_database(database_url or settings.database_url, TLS_DIR_NAME)


def get_settings(environ: Mapping[str, str] | None = None) -> Settings:
    """The settings of ``environ`` (default: the process environment), read now.

    Raises :class:`SettingsError` naming each variable whose value cannot be used.
    """
    try:
        if environ is None:
            return Settings()
        values = {}
        for key, value in environ.items():
            if not key.upper().startswith(ENV_PREFIX) or value == "":
                continue
            name = key[len(ENV_PREFIX) :].lower()
            if name in Settings.model_fields:
                values[name] = value
        return _GivenSettings(**values)  # the given mapping only, not os.environ
    except ValidationError as exc:
        raise _error(exc) from None
