"""Strict numerics for the tests: float64 available and rank promotion raising.

The simulator still defaults to float32 (SimConfig.dtype); tests that compare against float64
references ask for it explicitly.
"""

import os
import shutil
import tempfile
from pathlib import PurePath

# The tests run tiny shapes, where compiling is most of the time: compile without LLVM's
# optimisation passes (a third less time for the suite's heaviest module) and with XLA:CPU's older
# fusion emitters, which compile a loop body about twice as fast as the MLIR ones (measured on the
# line adjoint's gradient with the controller: 17.7 s against 9.3 s). Benchmarks and users keep XLA's
# defaults. Child processes of the tests inherit the flags.
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                           + " --xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false").strip()

import jax  # noqa: E402
import pytest  # noqa: E402

from teleop_jax.sim.realtime import use_one_core  # noqa: E402

# Under pytest-xdist each worker keeps to one core of its own (worker k to the k-th core it may use),
# set before JAX starts: XLA:CPU sizes its thread pools from the cores a process may use, and two
# workers with a two-thread pool each on two cores spend much of their time in each other's way
# (measured on 2 cores: 15 min 52 s and 30 CPU-minutes unpinned, 9 min 16 s and 17 pinned).
_worker = os.environ.get("PYTEST_XDIST_WORKER", "")
if _worker.startswith("gw") and hasattr(os, "sched_setaffinity"):
    _cores = sorted(os.sched_getaffinity(0))
    if len(_cores) > 1:
        use_one_core(_cores[int(_worker[2:]) % len(_cores)])

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

# One on-disk compilation cache per test run, shared by the workers and the CLI child processes: the
# modules compile many of the same programs (the same rollouts, the same learned channel), and each
# module's in-memory programs are dropped after it (`_free_compiled_programs`), so without it the
# same program is compiled again in every module and worker. A fresh directory per run keeps the
# suite's timing honest (nothing carries over from an earlier run); `pytest_sessionfinish` removes it.
_OWNS_CACHE = "TELEOP_JAX_TEST_COMPILE_CACHE" not in os.environ    # the controller, which the workers inherit from
if _OWNS_CACHE:
    os.environ["TELEOP_JAX_TEST_COMPILE_CACHE"] = tempfile.mkdtemp(prefix="teleop-jax-test-compile-cache-")
_CACHE = os.environ["TELEOP_JAX_TEST_COMPILE_CACHE"]
os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.1"
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.1)


def pytest_sessionfinish(session):
    if _OWNS_CACHE:      # after every worker has finished
        shutil.rmtree(_CACHE, ignore_errors=True)


@pytest.fixture(scope="module", autouse=True)
def _free_compiled_programs():
    """Drop every compiled program after each test module. Each XLA:CPU executable keeps about ten
    memory mappings until it is freed, and the whole suite in one process compiles enough of them to
    pass the kernel's limit (vm.max_map_count, 65 530 by default), where LLVM crashes with a
    segmentation fault in the middle of a later compile."""
    yield
    jax.clear_caches()


@pytest.fixture(scope="session")
def learn_dataset(tmp_path_factory):
    """A small generated dataset for the train / predict / tune CLI tests (windows of 20, stride 10)."""
    from teleop_jax.cli import main

    path = tmp_path_factory.mktemp("learn") / "small.h5"
    rc = main(["generate", "--preset", "small", "--set", "duration=1.0", "--set", "window=20", "--set", "stride=10",
               "--out", str(path), "--no-progress"])
    assert rc == 0
    return path


@pytest.fixture(scope="session")
def causal_dataset(tmp_path_factory):
    """A small dataset for the network-causal recipe: every step recorded (decimate 1)."""
    from teleop_jax.cli import main

    path = tmp_path_factory.mktemp("causal") / "small.h5"
    rc = main(["generate", "--preset", "small", "--set", "window=20", "--set", "stride=10", "--out", str(path),
               "--no-progress"])
    assert rc == 0
    return path


@pytest.fixture(scope="session")
def causal_run(causal_dataset, tmp_path_factory):
    """One tiny network-causal run per session, shared by the learned-channel, verify and sweep tests."""
    from teleop_jax.cli import main

    out = tmp_path_factory.mktemp("causal_run") / "run"
    # the fit alone: tests/test_deploy.py deploys a copy of it with tiny settings
    assert main(["train", "--data", str(causal_dataset), "--out", str(out), "--preset", "tiny", "--quiet",
                 "--deploy", "off"]) == 0
    return out


# The modules that take longest, longest first (seconds per module from `--durations` of the suite
# on 2 cores, 2026-12-20: test_demo 117, test_sim_adjoint 88, test_learned_channel 81,
# test_verify_cli 79, test_tune 74, test_finetune 69, test_design 55, test_sim_block 46; every
# other module under 25). The two workers, which take whole modules (`--dist loadscope`), each take
# the next module as they free up, so starting with the long ones evens out their finishing times;
# xdist's own order (most tests first) put most of these last, where one worker ran on alone.
# `scripts/test.sh` keeps this order (`--no-loadscope-reorder`).
SLOWEST_FIRST = ("test_demo", "test_deploy", "test_sim_adjoint", "test_learned_channel", "test_verify_cli", "test_tune",
                 "test_finetune", "test_design", "test_packets", "test_bad_inputs", "test_sim_block", "test_sim_api",
                 "test_channels")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(SLOWEST_FIRST)}
    module = lambda item: PurePath(item.nodeid.partition("::")[0]).stem
    items.sort(key=lambda item: rank.get(module(item), len(rank)))       # stable: the rest keep their order
