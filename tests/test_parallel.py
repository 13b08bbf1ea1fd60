"""Tasks on a process pool and on a real Dask cluster (scheduler + 2 workers on 127.0.0.1)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from vibalign import DeviceError, InputError, VibalignWarning
from vibalign.control._benchmark import run_trial, trial_specs
from vibalign.control._config import RestoreConfig
from vibalign.control._parallel import check_scheduler, map_tasks
from vibalign.sim._sequence import merge_sweeps, sweep_one_seed

distributed = pytest.importorskip("distributed")

START_TIMEOUT_S = 60.0


def _dask_command() -> list[str]:
    exe = Path(sys.executable).with_name("dask")
    if exe.exists():
        return [str(exe)]
    found = shutil.which("dask")
    return [found] if found else [sys.executable, "-m", "distributed.cli.dask_spec"]


class Cluster:
    """``dask scheduler`` and ``dask worker`` processes on 127.0.0.1, stopped by :meth:`close`."""

    def __init__(self, tmp: Path, n_workers: int = 2, worker_env: dict[str, str] | None = None):
        self.procs: list[subprocess.Popen] = []
        self.workers: list[subprocess.Popen] = []
        sched_file = tmp / "scheduler.json"
        base = _dask_command()
        self.procs.append(
            subprocess.Popen(
                [*base, "scheduler", "--host", "127.0.0.1", "--port", "0",
                 "--no-dashboard", "--scheduler-file", str(sched_file)],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            )
        )  # fmt: skip
        deadline = time.monotonic() + START_TIMEOUT_S
        while not sched_file.exists() or not sched_file.read_text().strip():
            if time.monotonic() > deadline or self.procs[0].poll() is not None:
                self.close()
                pytest.fail("dask scheduler did not start")
            time.sleep(0.2)
        self.address = json.loads(sched_file.read_text())["address"]
        for _ in range(n_workers):
            w = subprocess.Popen(
                [*base, "worker", self.address, "--nthreads", "1", "--no-nanny",
                 "--host", "127.0.0.1", "--no-dashboard", "--death-timeout", "60"],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                env={**os.environ, **(worker_env or {})},
            )  # fmt: skip
            self.procs.append(w)
            self.workers.append(w)
        with distributed.Client(self.address, timeout=START_TIMEOUT_S) as client:
            client.wait_for_workers(n_workers, timeout=START_TIMEOUT_S)

    def close(self) -> None:
        # workers first, while the scheduler still answers their goodbye (stopped together,
        # a worker retries the vanished scheduler for ~20 s); a test cluster needs no grace
        for group in (self.workers, [p for p in self.procs if p not in self.workers]):
            for p in group:
                if p.poll() is None:
                    p.terminate()
            for p in group:
                try:
                    p.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(timeout=10)


@pytest.fixture
def cluster(tmp_path):
    c = Cluster(tmp_path)
    try:
        yield c
    finally:
        c.close()


def _without_timing(rows):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


def test_scheduler_values_are_checked():
    assert check_scheduler(None) is None
    assert check_scheduler("local") == "local"
    assert check_scheduler("tcp://127.0.0.1:8786") == "tcp://127.0.0.1:8786"
    for bad in ("127.0.0.1:8786", "tcp://host", "http://x:1", "loc al"):
        with pytest.raises(InputError, match="scheduler"):
            check_scheduler(bad)
    with pytest.raises(InputError, match="workers"):
        list(map_tasks(abs, [1], workers=0))


def test_unreachable_scheduler_is_one_device_error(monkeypatch):
    monkeypatch.setattr("vibalign.control._parallel.CONNECT_TIMEOUT_S", 2.0)
    with pytest.raises(DeviceError, match="cannot connect"):
        list(map_tasks(abs, [1, -2], scheduler="tcp://127.0.0.1:9"))


def _threads_seen(_):
    import scipy.fft

    from vibalign.energy._core import fft_workers

    return fft_workers(), scipy.fft.get_workers()


def test_tasks_run_with_one_fft_worker_and_the_simulator_alone_with_all():
    from vibalign.energy._core import fft_workers

    assert fft_workers() == -1  # a lone simulation uses every core for its FFTs
    # in this process and in a pool, a task's FFTs run on one thread (the tasks take
    # the cores); an explicit workers=-1 would override scipy.fft.set_workers(1)
    assert list(map_tasks(_threads_seen, [0, 1], workers=1)) == [(1, 1), (1, 1)]
    assert list(map_tasks(_threads_seen, [0, 1], workers=2)) == [(1, 1), (1, 1)]
    assert fft_workers() == -1


def _pid(_):
    import os

    return os.getpid()


def test_a_task_pool_keeps_its_workers_across_maps():
    from vibalign.control._parallel import task_pool

    with task_pool(workers=2) as pool:
        first = list(map_tasks(_pid, range(6), pool=pool))
        again = list(pool.map(_pid, range(6)))
        assert list(map_tasks(abs, [3, -1, -7], pool=pool)) == [3, 1, 7]
    assert len(set(first) | set(again)) <= 2  # two workers, started once
    assert os_pid() not in set(first)
    with task_pool(workers=1) as here:
        assert list(here.map(_pid, range(2))) == [os_pid()] * 2
    with pytest.raises(InputError, match="workers"):
        with task_pool(workers=0):
            pass


def os_pid():
    import os

    return os.getpid()


_KILLED_PARENT = """
import os, signal, sys
from vibalign.control._parallel import task_pool
from vibalign.control._parallel import map_tasks
import test_parallel as t
with task_pool(workers=2) as pool:
    pids = sorted(set(map_tasks(t._pid, range(8), pool=pool)))
    print("PIDS", *pids, flush=True)
    os.kill(os.getpid(), signal.SIGKILL)
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie (exited, not yet reaped by init) counts as gone
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] != "Z"
    except (OSError, IndexError):
        return True


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_pool_workers_end_when_their_parent_is_killed(tmp_path):
    """A benchmark killed by a job scheduler leaves no idle workers behind."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), *sys.path])}
    # to a file, not a pipe: workers left behind would hold a pipe open
    log = tmp_path / "out.txt"
    with log.open("w") as f:
        rc = subprocess.run(
            [sys.executable, "-c", _KILLED_PARENT], stdout=f, stderr=f, env=env, timeout=120
        ).returncode
    text = log.read_text()
    assert rc == -9, text[-2000:]
    line = next((ln for ln in text.splitlines() if ln.startswith("PIDS ")), "")
    pids = [int(v) for v in line.split()[1:]]
    assert pids, text[-2000:]
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline and any(_alive(p) for p in pids):
        time.sleep(0.2)
    assert not any(_alive(p) for p in pids)


def _trim_threshold(_):
    import os

    return os.environ.get("MALLOC_TRIM_THRESHOLD_")


def test_a_local_cluster_starts_its_workers_without_dask_s_malloc_trim(monkeypatch):
    # Dask's nannies set MALLOC_TRIM_THRESHOLD_=65536 (which made restorations 2-3x
    # slower there); task_pool unsets it for the LocalCluster it starts
    from vibalign.control._parallel import TRIM_VARIABLE, task_pool

    monkeypatch.delenv(TRIM_VARIABLE, raising=False)
    assert distributed.nanny._get_env_variables("distributed.nanny.pre-spawn-environ").get(
        TRIM_VARIABLE
    ), "this Dask no longer sets the trim threshold: drop the override"
    with task_pool(workers=1, scheduler="local") as pool:
        assert list(pool.map(_trim_threshold, range(2))) == [None, None]


def test_pool_keeps_order():
    assert list(map_tasks(abs, [3, -1, -7], workers=2)) == [3, 1, 7]


def test_benchmark_trials_on_a_cluster_equal_the_local_run_bit_for_bit(cluster):
    specs = trial_specs(1, preset="small", axes=("translation",))[:2]
    cfgs = [RestoreConfig(axis="translation").to_dict()] * len(specs)
    local = list(map_tasks(run_trial, specs, cfgs, workers=1))
    with warnings.catch_warnings():
        warnings.simplefilter("error", VibalignWarning)  # workers without the malloc trim
        remote = list(map_tasks(run_trial, specs, cfgs, scheduler=cluster.address))
    assert [r["id"] for r in remote] == [s["id"] for s in specs]
    assert _without_timing(remote) == _without_timing(local)


def test_workers_with_dask_s_malloc_trim_are_warned_about(tmp_path):
    trimmed = Cluster(tmp_path, n_workers=1, worker_env={"MALLOC_TRIM_THRESHOLD_": "65536"})
    try:
        with pytest.warns(VibalignWarning, match="1 Dask worker.*MALLOC_TRIM_THRESHOLD_"):
            assert list(map_tasks(abs, [-2, 3], scheduler=trimmed.address)) == [2, 3]
    finally:
        trimmed.close()


def test_the_cli_prints_a_library_warning_as_one_line(capsys):
    from vibalign.cli import _one_line_warnings

    with warnings.catch_warnings():  # restores warnings.showwarning after
        warnings.simplefilter("always")
        _one_line_warnings()
        _one_line_warnings()  # twice: still one line per warning
        warnings.warn("slow workers; fix them\nmore detail", VibalignWarning, stacklevel=1)
    assert capsys.readouterr().err == "vibalign: warning: slow workers; fix them\n"


def test_a_worker_killed_mid_run_is_retried_and_the_result_is_complete(cluster):
    options = {"axis": "translation", "offsets": [0.0, 2.0], "frames": 30, "preset": "small"}
    seeds = list(range(6))
    local = merge_sweeps(list(map_tasks(sweep_one_seed, seeds, [options] * 6, workers=1)))
    parts = []
    for part in map_tasks(sweep_one_seed, seeds, [options] * 6, scheduler=cluster.address):
        parts.append(part)
        if len(parts) == 1:  # the other worker is busy with a task of its own
            victim = cluster.workers[0]
            victim.kill()
            victim.wait(timeout=20)
    assert cluster.workers[0].poll() is not None
    remote = merge_sweeps(parts)
    assert remote.metric.shape == (6, 2)
    np.testing.assert_array_equal(remote.metric, local.metric)
    np.testing.assert_array_equal(remote.cnr, local.cnr)


@pytest.mark.parametrize(
    "args",
    [
        ["sweep", "--preset", "small", "--scheduler", "nowhere"],
        ["benchmark", "paper", "--preset", "small", "--scheduler", "tcp://host"],
        ["study", "--param", "kp=2", "--scheduler", "8786"],
    ],
)
def test_cli_bad_scheduler_is_one_line_exit_2(args, tmp_path):
    from typer.testing import CliRunner

    from vibalign.cli import app

    res = CliRunner().invoke(app, [*args, "--out-dir" if args[0] != "benchmark" else "--out",
                                   str(tmp_path / "x")])  # fmt: skip
    assert res.exit_code == 2, res.output
    assert "scheduler" in res.output and "Traceback" not in res.output
