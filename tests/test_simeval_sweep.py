"""``disco sweep`` (grid, heatmap, resume, Ray, a crashing cell) and ``disco plot-trajectories``."""

from __future__ import annotations

import contextlib
import csv
import importlib.util
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from matplotlib.image import imread

import study.simeval.jobs as jobs_module
from policies.copilots import CopilotConfig
from study.simeval.bench import _lpt_makespan, matmul_peak_gflops
from study.simeval.conditions import Condition
from study.simeval.errors import SimEvalError
from study.simeval.plots import heatmap_figure
from study.simeval.sweep import (
    SweepSpec,
    best_cells,
    load_cells,
    parse_list,
    seeding_comparison,
    sweep,
)
from study.simeval.trajplot import plot_trajectories

GAMMAS, RHOS = "0.2,1", "0,0.9"
EPISODES, REPEATS = 3, 2
MEASURES = ("success_rate", "crash_rate", "wrong_rate", "timeout_rate", "mean_time_s")


CliRunner = Callable[..., tuple[int, str, str]]
pytestmark = pytest.mark.usefixtures("one_thread")


def sweep_args(out: Path, ckpt: Path, *extra: str) -> list[str]:
    return [
        "sweep",
        "intersection",
        "--gammas",
        GAMMAS,
        "--rhos",
        RHOS,
        "--episodes",
        str(EPISODES),
        "--repeats",
        str(REPEATS),
        "--seed",
        "1",
        "--checkpoint",
        str(ckpt),
        "--out",
        str(out),
        *extra,
    ]


def spec(ckpt: Path) -> SweepSpec:
    return SweepSpec(
        "intersection",
        tuple(parse_list(GAMMAS, "gammas")),
        tuple(parse_list(RHOS, "rhos")),
        episodes=EPISODES,
        repeats=REPEATS,
        seed=1,
        checkpoint=str(ckpt),
    )


def rates(rows: list[dict[str, Any]]) -> dict[str, tuple]:
    return {r["key"]: (*(r[m] for m in MEASURES), tuple(r["per_repeat_success"])) for r in rows}


@pytest.fixture(scope="module")
def full(
    ckpts: dict[str, Path], tmp_path_factory: pytest.TempPathFactory
) -> tuple[Path, dict[str, Any]]:
    """The 2 × 2 grid run once through the CLI on 2 local worker processes."""
    out = tmp_path_factory.mktemp("full") / "grid"
    capsys_free = sweep_args(out, ckpts["diffusion"], "--workers", "2", "--json")
    stdout = subprocess.run(
        [sys.executable, "-c", "from app.cli import main; main()", *capsys_free],
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    ).stdout
    return out, json.loads(stdout)


def test_two_by_two_sweep_end_to_end(full: tuple[Path, dict[str, Any]]) -> None:
    out, result = full
    assert result["cells_total"] == result["cells_done"] == result["cells_run"] == 4
    assert result["failures"] == [] and result["seed"] == 1
    with (out / "cells.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert sorted((float(r["gamma"]), float(r["rho"])) for r in rows) == [
        (0.2, 0.0),
        (0.2, 0.9),
        (1.0, 0.0),
        (1.0, 0.9),
    ]
    for r in rows:
        assert r["task"] == "intersection" and r["seeding"] == "user" and r["seed"] == "1"
        per = [float(x) for x in r["per_repeat_success"].split(";")]
        assert len(per) == REPEATS and float(r["success_rate"]) == pytest.approx(np.mean(per))
        assert 0.0 <= float(r["crash_rate"]) <= 1.0
    assert len({r["worker_pid"] for r in rows}) == 2  # two local worker processes
    image = imread(out / "heatmap.png")
    assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 100
    manifest = json.loads((out / "sweep.json").read_text())
    assert manifest["shared"]["episodes"] == EPISODES and manifest["shared"]["beta"] == 0.0
    assert manifest["libraries"]["torch"] == torch.__version__
    top = max(float(r["success_rate"]) for r in rows)
    assert result["best"] and all(b["success_rate"] == top for b in result["best"])


def test_resume_after_an_interrupted_sweep(
    full: tuple[Path, dict[str, Any]],
    ckpts: dict[str, Path],
    tmp_path: Path,
    run_cli: CliRunner,
) -> None:
    out = tmp_path / "grid"
    ticks = []

    def interrupt() -> None:
        ticks.append(1)
        raise KeyboardInterrupt  # Ctrl-C right after the first cell was written

    with pytest.raises(KeyboardInterrupt):
        sweep(spec(ckpts["diffusion"]), out, workers=1, progress=interrupt)
    first = load_cells(out)
    assert len(first) == 1 and len(ticks) == 1
    with (out / "cells.csv").open("a") as fh:
        fh.write("user|1|0.9,intersection,corr")  # a line cut short by a kill
    code, stdout, err = run_cli(*sweep_args(out, ckpts["diffusion"], "--workers", "1"))
    assert code == 0 and "resuming: 1 cells already" in err and "3 to run" in err
    assert "cells_resumed: 1" in stdout
    rows = load_cells(out)
    assert len(rows) == 4
    kept = next(r for r in rows if r["key"] == first[0]["key"])
    assert kept["seconds"] == first[0]["seconds"]  # not run again
    assert rates(rows) == rates(load_cells(full[0]))  # the same as the uninterrupted sweep
    # other shared settings: refused, nothing lost
    code, _, err = run_cli(*sweep_args(out, ckpts["diffusion"], "--seed", "2"))
    assert code == 2 and "other settings" in err and "seed 1 -> 2" in err
    assert len(load_cells(out)) == 4


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass(frozen=True)
class RayHead:
    """A local one-node Ray cluster this module started."""

    address: str
    temp: Path  # its --temp-dir, and the TMPDIR of its workers


def _ray_command() -> Path:
    """The ``ray`` command beside this Python; skip — fail under CI=true — without Ray."""
    ray_bin = Path(sys.executable).with_name("ray")
    why = None
    if importlib.util.find_spec("ray") is None:  # not imported: see ray_head
        why = "could not import 'ray' (pip install -e '.[ray]')"
    elif not ray_bin.exists():
        why = f"the ray command is not installed beside {sys.executable}"
    if why is not None:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"Ray test cannot run under CI=true: {why}", pytrace=False)
        pytest.skip(why)
    return ray_bin


def _cluster_pids(temp: Path) -> list[int]:
    """Processes of the cluster whose TMPDIR is ``temp`` (workers rename themselves ray::…)."""
    pids = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            environ = (proc / "environ").read_bytes().split(b"\0")
        except OSError:
            continue
        if f"TMPDIR={temp}".encode() in environ:
            pids.append(int(proc.name))
    return pids


@pytest.fixture(scope="module")
def ray_head() -> Iterator[RayHead]:
    """``ray start --head`` on a free loopback port, 2 CPUs, no dashboard, no usage stats; ended
    (its process group, then any process left with its TMPDIR) after the module's tests.

    Ray (≥ 2.61) refuses a cluster without an authentication token: a random one is given to the
    head and to this process (the driver). Ray turns 127.0.0.1 into the machine's network address
    unless RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 (a one-node cluster on loopback only), which Ray
    reads when it is imported — so this test process must not import ray before.
    """
    ray_bin = _ray_command()
    if "ray" in sys.modules:
        pytest.fail("ray was imported before this fixture set RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0")
    port = _free_port()
    temp = Path(tempfile.mkdtemp(prefix="disco-ray-", dir="/tmp"))  # Ray's socket paths are short
    env = {
        "RAY_AUTH_TOKEN": secrets.token_hex(32),
        "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",
        "RAY_USAGE_STATS_ENABLED": "0",
    }
    log = open(temp / "head.log", "wb")  # noqa: SIM115 - closed below
    head = subprocess.Popen(
        [
            str(ray_bin),
            "start",
            "--head",
            f"--port={port}",
            "--num-cpus=2",
            "--object-store-memory=100000000",
            "--include-dashboard=false",
            "--disable-usage-stats",
            f"--temp-dir={temp}",
            "--block",
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
        env={**os.environ, **env, "TMPDIR": str(temp)},  # workers keep checkpoint copies there
        start_new_session=True,  # its own process group, so the fixture can end all of it
    )
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                if time.monotonic() > deadline or head.poll() is not None:
                    tail = (temp / "head.log").read_text(errors="replace")[-2000:]
                    pytest.fail(f"the local Ray head did not start:\n{tail}")
                time.sleep(0.5)
        with pytest.MonkeyPatch.context() as mp:
            for key, value in env.items():
                mp.setenv(key, value)
            yield RayHead(f"127.0.0.1:{port}", temp)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(head.pid, signal.SIGTERM)
        with contextlib.suppress(subprocess.TimeoutExpired):
            head.wait(timeout=2)
        with contextlib.suppress(ProcessLookupError):  # what of its group is left
            os.killpg(head.pid, signal.SIGKILL)
        head.wait(timeout=10)
        for pid in _cluster_pids(temp):  # a worker outside the group, if any
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        log.close()
        shutil.rmtree(temp, ignore_errors=True)


def read_cells(out: Path) -> dict[str, dict[str, str]]:
    """``cells.csv`` as written, by key, less what differs between runs (time, worker)."""
    with (out / "cells.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len({r["key"] for r in rows}) == len(rows)
    skip = ("seconds", "worker_pid")
    return {r["key"]: {k: v for k, v in r.items() if k not in skip} for r in rows}


def test_ray_sweep_writes_the_cells_of_local_workers(
    full: tuple[Path, dict[str, Any]],
    ckpts: dict[str, Path],
    ray_head: RayHead,
    tmp_path: Path,
    run_cli: CliRunner,
) -> None:
    out = tmp_path / "grid"
    code, stdout, err = run_cli(
        *sweep_args(out, ckpts["diffusion"], "--ray-address", ray_head.address, "--json")
    )
    assert code == 0, err
    result = json.loads(stdout)
    assert result["failures"] == [] and result["retries"] == [] and result["cells_run"] == 4
    assert read_cells(out) == read_cells(full[0])  # every column, as text: bit for bit
    assert os.getpid() not in {r["worker_pid"] for r in load_cells(out)}  # ran in Ray workers
    with pytest.raises(SimEvalError, match="cannot connect to Ray"):
        sweep(spec(ckpts["diffusion"]), tmp_path / "g2", ray_address=f"127.0.0.1:{_free_port()}")


def test_a_ray_worker_killed_mid_cell_is_retried(
    full: tuple[Path, dict[str, Any]],
    ckpts: dict[str, Path],
    ray_head: RayHead,
    tmp_path: Path,
    run_cli: CliRunner,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The first try of one cell writes its worker's pid, runs the cell and then waits, so the
    test's SIGKILL always lands before that try returns (no race); the cell is run again, by
    another worker, and its row is the one local workers write."""
    victim = "user|1|0.9"
    pid_file = tmp_path / "victim.pid"

    def report_then_run(job: jobs_module.CellJob, blob: bytes | None) -> dict[str, Any]:
        # Runs in a Ray worker (a local function: Ray ships it by value); there the module
        # holds the real ray_execute.
        from study.simeval import jobs

        first = job.key == victim and not pid_file.exists()
        if first:
            tmp = pid_file.with_suffix(f".{os.getpid()}")
            tmp.write_text(str(os.getpid()))
            os.replace(tmp, pid_file)
        result = jobs.ray_execute(job, blob)
        if first:
            time.sleep(300)  # killed before this returns; if not, the test fails below
        return result

    seen: list[tuple[int, bytes]] = []  # (pid, its command line)
    killed: list[int] = []

    def kill_the_first_try() -> None:
        deadline = time.monotonic() + 240
        while not pid_file.exists():
            if time.monotonic() > deadline:
                return
            time.sleep(0.05)
        pid = int(pid_file.read_text())
        seen.append((pid, Path(f"/proc/{pid}/cmdline").read_bytes()))
        if pid != os.getpid() and seen[0][1].startswith(b"ray::report_then_run"):  # its worker
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    monkeypatch.setattr(jobs_module, "ray_execute", report_then_run)
    killer = threading.Thread(target=kill_the_first_try, daemon=True)
    killer.start()
    out = tmp_path / "grid"
    args = sweep_args(out, ckpts["diffusion"], "--ray-address", ray_head.address, "--json")
    args[args.index("--rhos") + 1] = "0.9"  # two cells: (0.2, 0.9) and the victim (1, 0.9)
    code, stdout, err = run_cli(*args)
    killer.join(timeout=10)
    assert code == 0, err
    assert len(killed) == 1, seen
    result = json.loads(stdout)
    assert result["failures"] == [] and result["cells_run"] == 2
    assert [(r["key"], r["attempt"]) for r in result["retries"]] == [(victim, 2)]
    assert "WorkerCrashedError" in result["retries"][0]["error"]
    assert f"retrying: {victim} (disco, gamma=1, rho=0.9" in err and "(try 2)" in err
    local = read_cells(full[0])
    assert read_cells(out) == {k: local[k] for k in ("user|0.2|0.9", victim)}  # bit for bit
    row = next(r for r in load_cells(out) if r["key"] == victim)
    assert row["worker_pid"] != killed[0]  # the retry ran in another worker


def test_a_crashing_cell_is_reported_and_loses_nothing(
    ckpts: dict[str, Path],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    run_cli: CliRunner,
) -> None:
    real = jobs_module.execute_job

    def flaky(job: jobs_module.CellJob) -> dict[str, Any]:
        if job.copilot["gamma"] == 1.0 and job.copilot["rho"] == 0.9:
            raise RuntimeError("boom")
        return real(job)

    monkeypatch.setattr(jobs_module, "execute_job", flaky)
    out = tmp_path / "grid"
    args = sweep_args(out, ckpts["diffusion"], "--workers", "1", "--episodes", "2")
    args[args.index("--repeats") + 1] = "1"
    code, _, err = run_cli(*args)
    assert code == 1
    assert "failed: user|1|0.9 (disco, gamma=1, rho=0.9, beta=0, seeding=user)" in err
    assert "RuntimeError: boom" in err
    assert len(load_cells(out)) == 3
    with (out / "failures.csv").open() as fh:
        failed = list(csv.DictReader(fh))
    assert [(f["gamma"], f["rho"], f["error"]) for f in failed] == [
        ("1.0", "0.9", "RuntimeError: boom")
    ]
    monkeypatch.setattr(jobs_module, "execute_job", real)
    code, stdout, err = run_cli(*args)
    assert code == 0 and "3 to run" not in err and "1 to run" in err
    assert len(load_cells(out)) == 4 and not (out / "failures.csv").exists()


def test_arm_sweeps_compare_seedings() -> None:
    arm = SweepSpec("block-choice", (0.3, 1.0), (0.5, 1.0), episodes=1, repeats=1)
    assert arm.seedings == ("user", "hybrid") and len(arm.cells()) == 8
    assert arm.config("hybrid", 0.3, 1.0).beta == 0.3  # the arm preset's β
    rows = [
        {"seeding": s, "gamma": g, "rho": r, "success_rate": v, "per_repeat_success": [v]}
        for (s, g, r), v in zip(arm.cells(), [0.9, 0.5, 0.6, 0.9, 0.2, 0.3, 0.4, 0.1], strict=True)
    ]
    best = best_cells(rows)
    assert [(b["seeding"], b["gamma"], b["rho"]) for b in best] == [
        ("user", 0.3, 0.5),
        ("user", 1.0, 1.0),
        ("hybrid", 1.0, 0.5),
    ]
    cmp = seeding_comparison(rows)
    assert [c["seeding"] for c in cmp] == ["user", "hybrid"]
    assert cmp[0]["mean_success"] == pytest.approx(0.725) and cmp[1]["best_success"] == 0.4
    assert 0.0 < cmp[0]["rank_sum_p"] < 0.05
    fig = heatmap_figure("block-choice", "corrupted", arm.gammas, arm.rhos, arm.seedings, rows[:-1])
    assert len(fig.axes) == 3  # two panels and the colour bar; the missing cell is left grey


def test_grid_values_are_checked() -> None:
    assert parse_list("0, 0.5,0.5,1", "rhos") == [0.0, 0.5, 1.0]
    for bad in ("", " , ", "nan", "2"):
        with pytest.raises(SimEvalError):
            parse_list(bad, "gammas")
    with pytest.raises(SimEvalError, match="gammas must list"):
        SweepSpec("intersection", (), (0.0,))
    with pytest.raises(SimEvalError, match="unknown task"):
        SweepSpec("highway", (0.1,), (0.0,))


def test_plot_trajectories(ckpts: dict[str, Path], tmp_path: Path, run_cli: CliRunner) -> None:
    png = tmp_path / "car.png"
    args = ["plot-trajectories", "intersection", "--episodes", "2", "--out", str(png), "--json"]
    args += ["--checkpoint", str(ckpts["diffusion"])]
    args += ["--state-based-checkpoint", str(ckpts["state-based"])]
    code, stdout, _ = run_cli(*args)
    assert code == 0
    result = json.loads(stdout)
    assert result["goal"] == "left" and len(result["conditions"]) == 5
    assert all(sum(c["outcomes"].values()) == 2 for c in result["conditions"])
    assert imread(png).ndim == 3
    arm_png = plot_trajectories(
        "block-choice",
        tmp_path / "arm.png",
        episodes=2,
        conditions=[Condition("No Copilot", CopilotConfig.preset("block-choice", "none"))],
    )
    assert arm_png["goal"] is None and imread(arm_png["out"]).ndim == 3
    with pytest.raises(SimEvalError, match=".png"):
        plot_trajectories("intersection", tmp_path / "x.jpg", conditions=[])


def test_bench_helpers() -> None:
    assert _lpt_makespan([3.0, 3.0, 2.0, 2.0, 2.0], 2) == 7.0
    assert _lpt_makespan([5.0, 1.0], 8) == 5.0
    assert matmul_peak_gflops(seconds=0.05, size=256) > 0


def test_local_workers_end_with_the_process_that_started_them(tmp_path: Path) -> None:
    # A parent that starts a pool of local workers and is then killed: no worker runs on.
    script = tmp_path / "parent.py"
    script.write_text(
        "import os, time\n"
        "from concurrent.futures import ProcessPoolExecutor\n"
        "from multiprocessing import get_context\n"
        "from study.simeval.jobs import _worker_init\n"
        "def pid(_):\n"
        "    return os.getpid()\n"
        "if __name__ == '__main__':\n"
        "    pool = ProcessPoolExecutor(2, mp_context=get_context('spawn'),\n"
        "                               initializer=_worker_init, initargs=(os.getpid(),))\n"
        "    list(pool.map(pid, range(4)))\n"
        "    print(' '.join(str(p) for p in pool._processes), flush=True)\n"
        "    time.sleep(60)\n"
    )
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(root)}
    parent = subprocess.Popen(
        [sys.executable, str(script)], stdout=subprocess.PIPE, text=True, cwd=root, env=env
    )
    assert parent.stdout is not None
    workers = [int(p) for p in parent.stdout.readline().split()]
    assert len(workers) == 2
    parent.kill()
    parent.wait()

    def running(pid: int) -> bool:  # a zombie (killed, not yet reaped) does not run
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
        except OSError:
            return False
        return stat.rsplit(")", 1)[1].split()[0] != "Z"

    deadline = time.monotonic() + 10
    while any(running(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(running(p) for p in workers)
