"""Diffusion Policy (Chi et al. 2023): configuration and modeling, LeRobot-style.

The names below are imported on first use, so ``policies.diffusion.configuration`` can be read
without loading torch (the web server checks training forms with it)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from policies.diffusion.configuration import DiffusionConfig
    from policies.diffusion.modeling import ConditionalUnet1D, DiffusionModel, DiffusionPolicy

__all__ = ["ConditionalUnet1D", "DiffusionConfig", "DiffusionModel", "DiffusionPolicy"]


def __getattr__(name: str) -> Any:
    if name == "DiffusionConfig":
        from policies.diffusion.configuration import DiffusionConfig

        return DiffusionConfig
    if name in ("ConditionalUnet1D", "DiffusionModel", "DiffusionPolicy"):
        from policies.diffusion import modeling

        return getattr(modeling, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
