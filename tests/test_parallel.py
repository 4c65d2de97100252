"""Worker processes (scpipeline.common.parallel): outcomes across them equal one in-process
batch; a worker has its maker's environment and the modules its maker had imported."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from scpipeline.common import parallel
from scpipeline.core import metrics, scenario, types
from scpipeline.core import rollout as ro
from scpipeline.core.params import from_dict

P = from_dict({"scenario": {"post_end_s": 1.0}})


def test_outcomes_in_two_processes_equal_one_batch() -> None:
    speeds = np.random.default_rng(2).uniform(15.0, 80.0, 25)
    crossing, start = scenario.paper_start(speeds, 50.0, P)
    # The log decider follows the recorded AV of an SC rollout (each episode its own row).
    rec = ro.rollout(crossing, start, av=types.Decide("sc"), hv=types.ReactiveTruck(), params=P)
    av_log = types.Trajectory(s=rec.av_s, v=rec.av_v, a=rec.av_a, valid=rec.valid)
    cases: list[tuple[types.AVPolicy, types.TruckSource]] = [
        (types.Decide("sc"), types.ReactiveTruck()),
        (types.Decide("rss"), types.ConstantTruck()),
        (types.FollowLog(av_log), types.ReactiveTruck()),
    ]
    with parallel.process_pool(2) as pool:
        for av, hv in cases:
            opts = types.Options(record=False)
            r = ro.rollout(crossing, start, av=av, hv=hv, params=P, options=opts)
            ref = metrics.compute(r, crossing, P, start.speed_limit_kmh)
            got = parallel.outcomes(crossing, start, av=av, hv=hv, params=P, workers=3, pool=pool)
            for name, v in ref.values.items():
                a, b = np.asarray(v), np.asarray(got.values[name])
                same = (a == b).all() if a.dtype == object else np.array_equal(a, b, equal_nan=True)
                assert same and np.array_equal(ref.valid[name], got.valid[name]), (av, name)
            assert (ref.speed_bin == got.speed_bin).all()


def _worker_env(name: str) -> str | None:
    return os.environ.get(name)


def test_a_worker_has_the_environment_of_the_process_that_made_its_pool(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # The fork server is running after the first pool; a variable set afterwards reaches
    # the workers of the next pool (they are forked from the server, not from here).
    with parallel.process_pool(1) as pool:
        assert pool.submit(_worker_env, "SCPIPE_TEST_POOL_ENV").result() is None
    monkeypatch.setenv("SCPIPE_TEST_POOL_ENV", "set after the server started")
    monkeypatch.delenv("HOME", raising=False)
    with parallel.process_pool(1) as pool:
        assert pool.submit(_worker_env, "SCPIPE_TEST_POOL_ENV").result() == (
            "set after the server started"
        )
        assert pool.submit(_worker_env, "HOME").result() is None


_PRELOAD_PROBE = """\
import sys

from scpipeline.common import parallel


def loaded() -> list[str]:
    return sorted(sys.modules)


if __name__ == "__main__":
    # Imported here, not at the top: a worker that ran this file (as multiprocessing does
    # with the main module) would not have them; one forked from the fork server has those
    # the server may preload (the core's), and not the others (the store: polars).
    import scpipeline.core.rss  # noqa: F401
    import scpipeline.store  # noqa: F401

    with parallel.process_pool(2) as pool:
        print("\\n".join(pool.submit(loaded).result()))
"""


def test_workers_start_with_the_core_their_process_had_imported_and_without_polars(
    tmp_path: Path,
) -> None:
    probe = tmp_path / "probe.py"
    probe.write_text(_PRELOAD_PROBE)
    run = subprocess.run(
        [sys.executable, str(probe)], capture_output=True, text=True, cwd=tmp_path, check=False
    )
    assert run.returncode == 0, run.stderr
    loaded = run.stdout.split()
    assert "scpipeline.core.rss" in loaded and "scpipeline.common.parallel" in loaded
    assert "scpipeline.store" not in loaded and "polars" not in loaded


_ASKED_PROBE = """\
import sys

from scpipeline.common import parallel


def has_signal() -> bool:
    return "scipy.signal" in sys.modules


if __name__ == "__main__":
    with parallel.process_pool(1, preload=sys.argv[1:]) as pool:
        print(pool.submit(has_signal).result())
"""


def test_a_pool_may_ask_its_server_for_a_module_its_process_has_not_imported(
    tmp_path: Path,
) -> None:
    probe = tmp_path / "probe.py"
    probe.write_text(_ASKED_PROBE)

    def worker_has_signal(*preload: str) -> str:
        run = subprocess.run(
            [sys.executable, str(probe), *preload],
            capture_output=True,
            text=True,
            cwd=tmp_path,
            check=False,
        )
        assert run.returncode == 0, run.stderr
        return run.stdout.strip()

    assert worker_has_signal("scipy.signal") == "True"
    assert worker_has_signal() == "False"
    with pytest.raises(ValueError, match=r"fork server may import: \['polars'\]"):
        parallel.process_pool(1, preload=["polars", "numpy"])


_EVERYTHING = """\
import importlib, json, pkgutil, sys
import scpipeline
for m in pkgutil.walk_packages(scpipeline.__path__, "scpipeline."):
    try:
        importlib.import_module(m.name)
    except ImportError:  # an optional extra (Airflow)
        pass
from scpipeline.common import parallel
print(json.dumps(parallel.server_preload()))
"""

_SERVER = """\
import json, os, sys
for name in json.loads(sys.argv[1]):
    __import__(name)
threads = [open(f"/proc/self/task/{t}/comm").read().strip() for t in os.listdir("/proc/self/task")]
libraries = [m for m in ("polars", "pyarrow", "deltalake", "pandas") if m in sys.modules]
print(json.dumps({"threads": threads, "libraries": libraries}))
"""


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="reads threads from /proc")
def test_what_a_fork_server_imports_starts_no_thread_of_polars_arrow_or_jemalloc() -> None:
    # What the server of a process that imported every module of the project would
    # import, imported in a fresh process: none of the libraries that start threads at
    # import, and none of their threads (numpy's and scipy's OpenBLAS threads are named
    # after the process).
    run = subprocess.run(
        [sys.executable, "-c", _EVERYTHING], capture_output=True, text=True, check=True
    )
    preload = json.loads(run.stdout.strip().splitlines()[-1])
    assert "numpy" in preload and "scpipeline.core.rollout" in preload
    server = subprocess.run(
        [sys.executable, "-c", _SERVER, json.dumps(preload)],
        capture_output=True,
        text=True,
        check=True,
    )
    seen = json.loads(server.stdout.strip().splitlines()[-1])
    assert seen["libraries"] == []
    assert not any("jemalloc" in t or "polars" in t for t in seen["threads"]), seen["threads"]
