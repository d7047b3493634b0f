"""A training run saved and resumed (policies.training.Trainer): bit for bit the uninterrupted
run, in a new object and in a new process; the step hook's pause and stop; state files written
whole or not at all (policies.files)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from policies.checkpoint import Checkpoint, load_checkpoint
from policies.diffusion.configuration import DiffusionConfig
from policies.files import (
    StateFileError,
    WriteError,
    part_path,
    read_state_meta,
    write_atomic,
)
from policies.synthetic import synthetic_demos
from policies.training import Trainer, TrainingError, train

pytestmark = pytest.mark.usefixtures("one_thread")

STEPS = 24


def _config() -> DiffusionConfig:
    return DiffusionConfig(
        obs_dim=4, action_dim=2, down_dims=(8, 16), n_groups=4, batch_size=16, warmup_steps=4
    )


def _demos():  # noqa: ANN202
    return synthetic_demos(episodes=3, length=20)


def _same(a: Checkpoint, b: Checkpoint) -> bool:
    return a.state_dict.keys() == b.state_dict.keys() and all(
        torch.equal(a.state_dict[k], b.state_dict[k]) for k in a.state_dict
    )


@pytest.fixture(scope="module")
def straight() -> Checkpoint:
    return train(_demos(), _config(), STEPS, seed=3, progress=False, log_every=1)


def test_a_resumed_run_equals_the_uninterrupted_one(straight: Checkpoint, tmp_path: Path) -> None:
    first = Trainer(_demos(), _config(), STEPS, seed=3, log_every=1)
    stopped = first.run(lambda step, loss: "stop" if step == STEPS // 2 else None)
    assert stopped is None and first.step == STEPS // 2
    state = first.save_state(tmp_path / "state.pt")
    assert read_state_meta(state)["step"] == STEPS // 2
    second = Trainer.resume(state, _demos())
    assert second.step == STEPS // 2 and second.loss_log == first.loss_log
    resumed = second.run()
    assert resumed is not None
    assert _same(resumed, straight)
    assert resumed.provenance["loss_log"] == straight.provenance["loss_log"]
    # the uninterrupted run with another seed differs: the comparison can fail
    other = train(_demos(), _config(), STEPS, seed=4, progress=False)
    assert not _same(other, straight)


def test_a_run_saved_every_few_steps_resumes_in_a_new_process(
    straight: Checkpoint, tmp_path: Path
) -> None:
    state = tmp_path / "state.pt"
    first = Trainer(_demos(), _config(), STEPS, seed=3, log_every=1)
    # saves after steps 5, 10, 15, 20; stopped at 17, so the newest state is step 15's
    assert (
        first.run(lambda s, _: "stop" if s == 17 else None, state_path=state, save_every=5) is None
    )
    assert read_state_meta(state)["step"] == 15
    out = tmp_path / "resumed.pt"
    code = (
        "import sys, torch; torch.set_num_threads(1)\n"
        "from policies.synthetic import synthetic_demos\n"
        "from policies.training import Trainer\n"
        "t = Trainer.resume(sys.argv[1], synthetic_demos(episodes=3, length=20))\n"
        "assert t.step == 15\n"
        "t.run().save(sys.argv[2])\n"
    )
    subprocess.run([sys.executable, "-c", code, str(state), str(out)], check=True, timeout=300)
    assert _same(load_checkpoint(out), straight)


def test_the_hook_pauses_and_stops_the_run() -> None:
    answers = iter(["pause", "pause", None])
    calls: list[int] = []

    def hook(step: int, loss: float) -> str | None:
        calls.append(step)
        assert loss > 0
        if step == 2:
            return next(answers)
        return "stop" if step == 4 else None

    t = Trainer(_demos(), _config(), STEPS, seed=0)
    assert t.run(hook) is None
    assert calls == [1, 2, 2, 2, 3, 4] and t.step == 4
    assert t.paused_s > 0
    with pytest.raises(TrainingError, match="not 'later'"):
        t.run(lambda s, _: "later")


def test_a_state_of_other_demos_or_a_damaged_state_is_refused(tmp_path: Path) -> None:
    t = Trainer(_demos(), _config(), STEPS, seed=0)
    t.run(lambda s, _: "stop")
    state = t.save_state(tmp_path / "state.pt")
    with pytest.raises(TrainingError, match="demonstrations differ"):
        Trainer.resume(state, synthetic_demos(episodes=3, length=20, seed=9))
    cut = tmp_path / "cut.pt"
    cut.write_bytes(state.read_bytes()[:-100])
    with pytest.raises(TrainingError, match="damaged"):
        Trainer.resume(cut, _demos())
    with pytest.raises(StateFileError, match="damaged"):
        read_state_meta(cut)
    with pytest.raises(TrainingError, match="no saved state"):
        Trainer.resume(tmp_path / "missing.pt", _demos())


def test_a_write_to_a_full_disk_leaves_the_old_file_and_no_part(tmp_path: Path) -> None:
    target = write_atomic(tmp_path / "f.bin", b"old")
    part_path(target).symlink_to("/dev/full")  # writes there fail with ENOSPC, for real
    with pytest.raises(WriteError, match=f"out of disk space writing {target}$") as err:
        write_atomic(target, b"new" * 1000)
    assert err.value.errno == 28
    assert target.read_bytes() == b"old"
    assert not part_path(target).exists() and not part_path(target).is_symlink()
    missing = tmp_path / "file-not-folder"
    missing.write_text("")
    with pytest.raises(WriteError, match="could not write"):
        write_atomic(missing / "x.bin", b"x")
