"""Fixtures shared by several test modules."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest


@pytest.fixture(scope="module")
def one_thread() -> Iterator[None]:
    """Tiny torch ops on a shared 2-core machine: intra-op threads only add contention."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def ckpts(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Tiny intersection checkpoints, trained once per session (simulated-evaluation tests)."""
    from study.simeval.testing import tiny_checkpoints

    return tiny_checkpoints(tmp_path_factory.getbasetemp() / "simeval-checkpoints")


@pytest.fixture
def run_cli(capsys: pytest.CaptureFixture[str]) -> Callable[..., tuple[int, str, str]]:
    """Run ``disco ARGS`` in-process; returns (exit code, stdout, stderr)."""
    from app.cli import main

    def run(*args: str) -> tuple[int, str, str]:
        code = 0
        try:
            main(list(args))
        except SystemExit as exc:
            code = int(exc.code or 0)
        out, err = capsys.readouterr()
        return code, out, err

    return run


@pytest.fixture(scope="session")
def needs_browser() -> None:
    """Skip — fail under CI=true — naming what is missing when Chromium or Playwright is absent."""
    from app.bench_web import browser_problems

    problems = browser_problems()
    if problems:
        why = "; ".join(problems)
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"browser test cannot run under CI=true: {why}", pytrace=False)
        pytest.skip(why)


@pytest.fixture(scope="module")
def browser(needs_browser: None) -> Iterator[Any]:
    """Debian's Chromium through Playwright (the path and flags `disco bench web` uses)."""
    from playwright.sync_api import sync_playwright

    from app.bench_web import CHROMIUM_ARGS, chromium_path

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=chromium_path(), args=list(CHROMIUM_ARGS))
        try:
            yield b
        finally:
            b.close()
