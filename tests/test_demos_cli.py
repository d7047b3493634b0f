"""Demonstrations (record → file → load) and the CLI's contract: JSON out, one-line errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import mujoco
import numpy as np
import pytest

from sim.demos import DemoFileError, load_demos
from sim.recording import record_demos
from sim.tasks import make_expert

DISCO = [sys.executable, "-c", "from app.cli import main; main()"]


def disco(*args: str) -> subprocess.CompletedProcess:
    # Run from a fresh folder with its own database, so nothing lands in the checkout.
    work = Path(tempfile.mkdtemp(prefix="disco-cli-"))
    env = {**os.environ, "DISCO_DATABASE_URL": f"sqlite:///{work / 't.db'}"}
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1])
    return subprocess.run(
        [*DISCO, *args], capture_output=True, text=True, timeout=300, cwd=work, env=env
    )


def test_record_save_load_roundtrip(tmp_path: Path) -> None:
    demos = record_demos("intersection", episodes=8, seed=3, progress=False)
    assert demos.n_episodes == 8
    assert sorted(set(demos.goals)) == ["left", "right", "straight", "u-turn"]
    assert all(o == "success" for o in demos.outcomes)
    path = demos.save(tmp_path / "d.npz")
    back = load_demos(path)
    np.testing.assert_array_equal(back.obs, demos.obs)
    np.testing.assert_array_equal(back.actions, demos.actions)
    assert back.meta["task"] == "intersection" and back.meta["seed"] == 3
    assert back.meta["obs_fields"][0] == "x" and "code_version" in back.meta
    assert back.meta["libraries"]["mujoco"] == mujoco.__version__
    obs, act = back.episode(1)
    assert len(obs) == len(act) == back.episode_ends[1] - back.episode_ends[0]


def test_noise_changes_states_but_labels_stay_the_experts() -> None:
    clean = record_demos("intersection", episodes=2, seed=0, progress=False)
    noisy = record_demos("intersection", episodes=2, seed=0, noise=0.1, progress=False)
    assert not np.array_equal(clean.obs[: len(noisy.obs)][:50], noisy.obs[:50])
    expert = make_expert("intersection")
    obs, act = noisy.episode(0)
    expert.reset(str(noisy.goals[0]), obs[0])
    relabelled = np.stack([expert.act(o) for o in obs])
    np.testing.assert_allclose(relabelled, act, atol=1e-5)


def test_bad_demo_files(tmp_path: Path) -> None:
    with pytest.raises(DemoFileError, match="not found"):
        load_demos(tmp_path / "missing.npz")
    path = record_demos("intersection", episodes=1, progress=False).save(tmp_path / "d.npz")
    truncated = tmp_path / "t.npz"
    truncated.write_bytes(path.read_bytes()[:200])
    with pytest.raises(DemoFileError, match="corrupt or truncated"):
        load_demos(truncated)
    junk = tmp_path / "j.npz"
    np.savez(junk, obs=np.zeros((3, 2)))
    with pytest.raises(DemoFileError, match="lacks"):
        load_demos(junk)


def test_cli_help_lists_commands() -> None:
    out = disco("--help")
    assert out.returncode == 0
    for cmd in ("demos", "evaluate", "bench", "serve", "analyze", "study", "export", "bots"):
        assert cmd in out.stdout


def test_cli_demos_and_evaluate_json(tmp_path: Path) -> None:
    out = disco("demos", "intersection", "--episodes", "4", "--out", str(tmp_path / "d.npz"))
    assert out.returncode == 0, out.stderr
    assert load_demos(tmp_path / "d.npz").n_episodes == 4
    out = disco(
        "evaluate",
        "intersection",
        "--pilot",
        "clean",
        "--episodes",
        "4",
        "--repeats",
        "2",
        "--json",
    )
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    for key in ("success_rate", "wrong_rate", "crash_rate", "timeout_rate", "mean_time_s"):
        assert key in result
    assert [r["repeat"] for r in result["per_repeat"]] == [0, 1]
    assert result["success_rate"] == 1.0


def test_cli_evaluate_takes_the_real_time_settings() -> None:
    out = disco(
        "evaluate",
        "intersection",
        "--copilot",
        "disco",
        "--pilot",
        "clean",
        "--episodes",
        "2",
        "--delay",
        "2",
        "--replan",
        "3",
        "--json",
    )
    assert out.returncode == 0, out.stderr
    cfg = json.loads(out.stdout)["copilot_config"]
    assert (cfg["inference_delay"], cfg["replan_interval"]) == (2, 3)


@pytest.mark.parametrize(
    "args, message",
    [
        (("evaluate", "mars"), "unknown task 'mars'"),
        (("evaluate", "intersection", "--pilot", "drunk"), "unknown pilot 'drunk'"),
        (("evaluate", "intersection", "--episodes", "0"), "episodes and repeats must be >= 1"),
        (("demos", "block-choice", "--noise", "-1"), "noise must be in [0, 1]"),
        (("evaluate", "intersection", "--copilot", "disco", "--replan", "0"), "replan_interval"),
        (("evaluate", "intersection", "--copilot", "disco", "--delay", "-1"), "inference_delay"),
        (("serve", "--port", "-5"), "port"),
        (("bench", "copilot", "--threads", "0"), "threads and plans must be >= 1"),
        (("bench", "copilot", "--plans", "-1"), "threads and plans must be >= 1"),
    ],
)
def test_cli_bad_input_is_one_line_exit_2(args: tuple[str, ...], message: str) -> None:
    out = disco(*args)
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and message in lines[0], out.stderr


def test_cli_unwritable_out(tmp_path: Path) -> None:
    target = tmp_path / "ro"
    target.mkdir()
    target.chmod(0o500)
    out = disco("demos", "intersection", "--episodes", "1", "--out", str(target / "sub" / "d.npz"))
    target.chmod(0o700)
    if os.geteuid() == 0:
        # root ignores permission bits; a path under a regular file is unwritable for anyone.
        blocker = tmp_path / "file"
        blocker.write_text("x")
        out = disco("demos", "intersection", "--episodes", "1", "--out", str(blocker / "d.npz"))
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.startswith("error: ")


def test_cli_expert_failing_under_noise_is_a_clean_error(tmp_path: Path) -> None:
    out = disco(
        "demos", "intersection", "--episodes", "2", "--noise", "1", "--out", str(tmp_path / "d.npz")
    )
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "failed too often" in out.stderr.splitlines()[-1] and "lower --noise" in out.stderr
    assert not (tmp_path / "d.npz").exists()
