"""``disco study validate``: one ``FILE: field: message`` line per problem and exit code 2, or an
OK line and exit code 0; nothing created, no traceback, whatever the file holds."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CKPT = ROOT / "policies" / "checkpoints"

Run = Callable[..., tuple[int, str, str]]


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Run in an empty folder (so a database file would show) with the shipped checkpoints."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("DISCO_CHECKPOINT_DIR", raising=False)
    monkeypatch.delenv("DISCO_DATABASE_URL", raising=False)


def _write(tmp_path: Path, text: str, name: str = "study.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def _problems(out: str, path: Path) -> list[str]:
    lines = out.splitlines()
    assert all(line.startswith(f"{path}: ") for line in lines), lines
    return [line.removeprefix(f"{path}: ") for line in lines]


def test_a_good_file_is_one_ok_line_and_touches_no_database(run_cli: Run, tmp_path: Path) -> None:
    path = _write(tmp_path, 'task = "drawers"\n')
    code, out, err = run_cli("study", "validate", str(path))
    assert code == 0 and err == ""
    (line,) = _problems(out, path)
    assert line.startswith("OK: drawers, 3 conditions × 4 trials = 12 trials")
    assert "2 checkpoints checked" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["study.toml"]  # no disco.db


def test_json_is_checked_too(run_cli: Run, tmp_path: Path) -> None:
    path = _write(tmp_path, json.dumps({"task": "intersection"}), "study.json")
    code, out, _ = run_cli("study", "validate", "--skip-checkpoints", str(path))
    assert code == 0 and _problems(out, path)[0].startswith("OK: intersection")


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ('task = "drawers"\ntrials_per_condition = \n', "line 2, column 24: TOML syntax error: "),
        ('task = "drawers"\nname = "a" "b"\n', "line 2, column 12: TOML syntax error: "),
        ('task = "drawers"\ncolour = "red"\n', "colour: unknown field"),
        ('task = "juggling"\n', "task: unknown task 'juggling'; expected one of"),
        ('task = "block-choice"\ngoals = ["red", "green"]\n', "goals: ['green'] are not goals"),
        (
            'task = "drawers"\n[[conditions]]\nlabel = "a"\ncopilot = "magic"\n',
            "conditions[0].copilot: Input should be 'none', 'state-based' or 'disco'",
        ),
        (
            'task = "drawers"\n[[conditions]]\nlabel = "a"\n'
            '[[conditions]]\nlabel = "b"\ncopilot = "disco"\ngamma = 1.5\n',
            "conditions[1].gamma: must be ≤ 1 (got 1.5)",
        ),
        (
            'task = "drawers"\n[[conditions]]\nlabel = "s"\ncopilot = "state-based"\nrho = 1\n',
            "conditions[0]: rho does not apply to copilot 'state-based'",
        ),
        (
            'task = "drawers"\n[[conditions]]\nlabel = "a"\n[[conditions]]\nlabel = "a"\n',
            "conditions: duplicate labels ['a']",
        ),
        (
            'task = "block-choice"\n[corruption]\npedal_zero_prob = 0.5\npedal_index = 9\n',
            "corruption.pedal_index 9 is outside a 7-D action",
        ),
        (
            'task = "drawers"\n[questionnaires]\nnasa_tlx = "every-block"\n',
            "questionnaires.nasa_tlx = 'every-block' needs order_scheme = 'blocked'",
        ),
    ],
)
def test_each_kind_of_problem_is_one_line_naming_the_field(
    run_cli: Run, tmp_path: Path, text: str, expected: str
) -> None:
    path = _write(tmp_path, text)
    code, out, err = run_cli("study", "validate", "--skip-checkpoints", str(path))
    assert code == 2 and err == ""
    (line,) = _problems(out, path)
    assert line.startswith(expected), line


def test_json_syntax_errors_give_line_and_column(run_cli: Run, tmp_path: Path) -> None:
    path = _write(tmp_path, '{\n  "task": "drawers",\n}\n', "study.json")
    code, out, _ = run_cli("study", "validate", str(path))
    assert code == 2
    (line,) = _problems(out, path)
    assert line.startswith("line 3, column 1: JSON syntax error: "), line


@pytest.mark.parametrize(
    ("name", "text", "expected"),
    [
        ("study.yaml", "task: drawers\n", "a study config must end in .toml or .json"),
        ("study.json", "[1, 2]", "expected a table/object at the top level"),
    ],
)
def test_files_that_are_not_study_configs(
    run_cli: Run, tmp_path: Path, name: str, text: str, expected: str
) -> None:
    path = _write(tmp_path, text, name)
    code, out, _ = run_cli("study", "validate", str(path))
    assert code == 2 and _problems(out, path) == [expected]


def test_missing_file_and_folder(run_cli: Run, tmp_path: Path) -> None:
    missing, folder = tmp_path / "missing.toml", tmp_path / "folder.toml"
    folder.mkdir()
    code, out, err = run_cli("study", "validate", str(missing), str(folder))
    assert code == 2 and err == ""
    assert out.splitlines() == [
        f"{missing}: cannot read: No such file or directory",
        f"{folder}: cannot read: Is a directory",
    ]


def test_several_problems_are_several_lines(run_cli: Run, tmp_path: Path) -> None:
    path = _write(
        tmp_path,
        'task = "drawers"\ntrials_per_condition = 0\ncolour = "red"\n'
        '[[conditions]]\nlabel = "d"\ncopilot = "disco"\ngamma = 1.5\nbeta = -0.1\n'
        "[practice]\nduration_s = -1\n",
    )
    code, out, _ = run_cli("study", "validate", str(path))
    assert code == 2
    assert sorted(_problems(out, path)) == [
        "colour: unknown field",
        "conditions[0].beta: must be ≥ 0 (got -0.1)",
        "conditions[0].gamma: must be ≤ 1 (got 1.5)",
        "practice.duration_s: must be ≥ 0 (got -1)",
        "trials_per_condition: must be ≥ 1 (got 0)",
    ]


def test_several_files_each_get_their_lines_and_one_bad_file_fails_all(
    run_cli: Run, tmp_path: Path
) -> None:
    good = _write(tmp_path, 'task = "intersection"\n', "good.toml")
    bad = _write(tmp_path, 'task = "drawers"\nseed = -1\n', "bad.toml")
    code, out, _ = run_cli("study", "validate", "--skip-checkpoints", str(good), str(bad))
    assert code == 2
    lines = out.splitlines()
    assert lines[0].startswith(f"{good}: OK: ") and lines[1] == f"{bad}: seed: must be ≥ 0 (got -1)"


def test_missing_checkpoint_names_the_condition_and_the_working_directory(
    run_cli: Run, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "ckpts").mkdir()
    monkeypatch.setenv("DISCO_CHECKPOINT_DIR", str(tmp_path / "ckpts"))
    path = _write(
        tmp_path,
        'task = "drawers"\n[[conditions]]\nlabel = "d"\ncopilot = "disco"\n'
        'checkpoint = "ckpts/drawers-diffusion.pt"\n',
    )
    code, out, _ = run_cli("study", "validate", str(path))
    assert code == 2
    (line,) = _problems(out, path)
    missing = tmp_path.resolve() / "ckpts" / "drawers-diffusion.pt"
    assert line.startswith(f"conditions[0].checkpoint: checkpoint not found: {missing}")
    assert f"resolved from the working directory {tmp_path}" in line
    # the same file is fine with the checkpoints skipped
    assert run_cli("study", "validate", "--skip-checkpoints", str(path))[0] == 0


def test_a_checkpoint_outside_the_checkpoint_folders_is_refused_unlooked_at(
    run_cli: Run, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Whether the file exists or not, the message is the same (no file-existence oracle), and
    ``..`` or a symbolic link out of a checkpoint folder counts as outside."""
    folder = tmp_path / "ckpts"
    folder.mkdir()
    monkeypatch.setenv("DISCO_CHECKPOINT_DIR", str(folder))
    (tmp_path / "real.pt").write_bytes(b"x")
    (folder / "link.pt").symlink_to(tmp_path / "real.pt")  # in a checkpoint folder, pointing out
    given = [
        "/etc/passwd",
        "/etc/no-such-file",
        str(tmp_path / "real.pt"),
        f"{CKPT}/../../../etc/passwd",
        f"{folder}/../real.pt",
        "policies/checkpoints/epsilon/drawers-diffusion.pt",  # from this cwd: not the repository
        str(folder / "link.pt"),
    ]
    for skip in ((), ("--skip-checkpoints",)):
        messages = []
        for checkpoint in given:
            path = _write(
                tmp_path,
                'task = "drawers"\n[[conditions]]\nlabel = "d"\ncopilot = "disco"\n'
                f'checkpoint = "{checkpoint}"\n',
            )
            code, out, _ = run_cli("study", "validate", *skip, str(path))
            assert code == 2, out
            (line,) = _problems(out, path)
            assert line.startswith(f"conditions[0].checkpoint: checkpoint {checkpoint!r}"), line
            registry = Path(os.environ["DISCO_REGISTRY_DIR"]).resolve()  # the test's own
            assert f"is outside the checkpoint folders ({CKPT}, {folder}, {registry})" in line
            messages.append(line.replace(repr(checkpoint), "X"))
        assert len(set(messages[:5])) == 1, messages  # there or not: the same message


def test_a_missing_default_checkpoint_says_it_was_the_default(
    run_cli: Run, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("DISCO_CHECKPOINT_DIR", str(tmp_path / "none-here"))
    path = _write(tmp_path, 'task = "block-choice"\n')
    code, out, _ = run_cli("study", "validate", str(path))
    assert code == 2
    lines = _problems(out, path)
    assert [line.split(":")[0] for line in lines] == [
        "conditions[1].checkpoint (left out",
        "conditions[2].checkpoint (left out",
    ]
    assert "block-choice-state-based.pt" in lines[0] and "block-choice-diffusion.pt" in lines[1]


@pytest.mark.parametrize(
    ("condition", "expected"),
    [
        (  # a State-Based checkpoint for DiSCo
            f'copilot = "disco"\ncheckpoint = "{CKPT / "drawers-state-based.pt"}"\n',
            "holds a 'state-based' policy, but a 'diffusion' policy is needed",
        ),
        (  # another task's checkpoint
            f'copilot = "disco"\ncheckpoint = "{CKPT / "block-choice-diffusion.pt"}"\n',
            "expects obs_dim 29, the task has 37",
        ),
    ],
)
def test_a_checkpoint_that_does_not_fit(
    run_cli: Run, tmp_path: Path, condition: str, expected: str
) -> None:
    path = _write(tmp_path, f'task = "drawers"\n[[conditions]]\nlabel = "x"\n{condition}')
    code, out, _ = run_cli("study", "validate", str(path))
    assert code == 2
    (line,) = _problems(out, path)
    assert line.startswith("conditions[0].checkpoint: ") and expected in line, line


def test_a_not_a_checkpoint_file_and_the_practice_condition(
    run_cli: Run, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("DISCO_CHECKPOINT_DIR", str(tmp_path))  # a checkpoint folder
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    path = _write(
        tmp_path,
        'task = "drawers"\n[[conditions]]\nlabel = "N"\n'
        '[practice.condition]\nlabel = "P"\ncopilot = "state-based"\n'
        f'checkpoint = "{junk}"\n',
    )
    code, out, _ = run_cli("study", "validate", str(path))
    assert code == 2
    (line,) = _problems(out, path)
    assert line.startswith(f"practice.condition.checkpoint: checkpoint {junk} is corrupt")


def test_unbalanced_goals_are_a_warning_not_a_problem(run_cli: Run, tmp_path: Path) -> None:
    path = _write(tmp_path, 'task = "drawers"\ntrials_per_condition = 6\n')
    code, out, _ = run_cli("study", "validate", "--skip-checkpoints", str(path))
    assert code == 0
    warning, ok = _problems(out, path)
    assert warning.startswith("warning: trials_per_condition: 6 is not a multiple of the 4 goals")
    assert ok.startswith("OK: ")


def test_an_unexpected_error_is_a_line_too(
    run_cli: Run, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import study.validate

    def broken(path: Path, *, checkpoints: bool = True) -> None:
        raise KeyError("bug")

    monkeypatch.setattr(study.validate, "check_study_config", broken)
    path = _write(tmp_path, 'task = "drawers"\n')
    code, out, err = run_cli("study", "validate", str(path))
    assert code == 2 and err == ""
    assert _problems(out, path) == ["internal error: KeyError: 'bug'"]


def test_no_traceback_from_the_installed_command(tmp_path: Path) -> None:
    bad_toml = _write(tmp_path, "task = [\n", "bad.toml")
    bad_bytes = tmp_path / "bytes.toml"
    bad_bytes.write_bytes(b'task = "\xff"\n')
    good = _write(tmp_path, 'task = "intersection"\n', "good.toml")
    args = [str(p) for p in (bad_toml, bad_bytes, good, tmp_path / "missing.json")]
    proc = subprocess.run(
        [sys.executable, "-m", "app.cli", "study", "validate", "--skip-checkpoints", *args],
        cwd=tmp_path,
        env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stdout + proc.stderr and proc.stderr == ""
    lines = proc.stdout.splitlines()
    assert len(lines) == 4
    assert lines[0] == f"{bad_toml}: line 1 (end of file): TOML syntax error: Invalid value"
    assert lines[1].startswith(f"{bad_bytes}: cannot read: not UTF-8 text")
    assert lines[2].startswith(f"{good}: OK: intersection")
    assert lines[3] == f"{tmp_path / 'missing.json'}: cannot read: No such file or directory"


def test_disco_study_create_refuses_a_checkpoint_outside_the_folders(
    run_cli: Run, tmp_path: Path
) -> None:
    path = _write(
        tmp_path,
        'task = "drawers"\n[[conditions]]\nlabel = "d"\ncopilot = "disco"\n'
        'checkpoint = "/etc/passwd"\n',
    )
    url = f"sqlite:///{tmp_path / 'study.db'}"
    code, out, err = run_cli("study", "create", "--config", str(path), "--db", url)
    assert code == 2 and out == "" and "Traceback" not in err
    assert err.startswith("error: ") and "conditions[0].checkpoint: checkpoint '/etc/passwd'" in err
    assert "is outside the checkpoint folders" in err
    code, _, err = run_cli("study", "show", "--study", "1", "--db", url)
    assert code == 2 and "no study" in err  # nothing was created
