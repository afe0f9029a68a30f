"""Strict numerics for the tests: float64 available and rank promotion raising.

The simulator still defaults to float32 (SimConfig.dtype); tests that compare against float64
references ask for it explicitly.
"""

import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")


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
    assert main(["train", "--data", str(causal_dataset), "--out", str(out), "--preset", "tiny", "--quiet"]) == 0
    return out
