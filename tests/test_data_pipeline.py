"""Dataset generation, store, splits and preprocessing (issue 3). Tiny configs, shared compiles."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

h5py = pytest.importorskip("h5py", reason="the dataset store needs h5py (the `learn` extra)")

from teleop_jax.cli import main
from teleop_jax.data import (DataConfig, assign_kinds, config_from_dict, gather, load_config, preset,
                             simulate_trajectories)
from teleop_jax.data.generate import SNRAccumulator, learning_arrays
from teleop_jax.data.windows import band_bounds, prepare
from teleop_jax.errors import UserError
from teleop_jax.data import dataset
from teleop_jax.io import store

REPO = Path(__file__).resolve().parents[1]

# 6 trajectories x 1 s at 1 ms; windows of 20, stride 3; generated 4 at a time (so the last chunk is
# short and padded). Every test that simulates uses this config or one differing only in fields that
# do not recompile (seed, n_trajectories, chunking, preprocessing).
TINY = dict(n_trajectories=6, duration=1.0, jitter_sample_time=0.25, noise_sample_time=0.05, window=20, stride=3,
            chunk_trajectories=4, seed=3, kinds={"step": 1, "sine": 1, "spline": 1, "mixture": 1})


def tiny(**changes) -> DataConfig:
    return config_from_dict({**TINY, **changes})


def sha(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def tiny_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "tiny.h5"
    dataset.generate_dataset(tiny(), path)
    return path


@pytest.fixture(scope="module")
def tiny_data(tiny_file):
    return dataset.load_dataset(tiny_file)


# ---- config validation -------------------------------------------------------------------------
@pytest.mark.parametrize("change, message", [
    (dict(noise_power=-1.0), "noise_power"),
    (dict(window=5000), "longer than a trajectory"),
    (dict(kinds={"square": 1}), "unknown force kind"),
    (dict(n_trajectories=0), "n_trajectories"),
    (dict(duration=1.0005), "whole number of steps"),
    (dict(max_delay=0.12), "max_delay"),
    (dict(test_fraction=1.5), "test_fraction"),
    (dict(params={"master_mass": -1}), "master_mass"),
    (dict(bogus=1), "unknown setting"),
])
def test_invalid_config_rejected(change, message):
    with pytest.raises(UserError, match=message):
        tiny(**change)


def test_invalid_config_rejected_by_cli_before_any_work(tmp_path, capsys):
    out = tmp_path / "never.h5"
    code = main(["generate", "--preset", "small", "--set", "noise_power=-1", "--out", str(out), "--no-progress"])
    assert code == 2 and not out.exists()
    assert "noise_power" in capsys.readouterr().err
    code = main(["generate", "--preset", "small", "--set", "window=100000", "--out", str(out), "--no-progress"])
    assert code == 2 and not out.exists()


def test_presets_and_toml(tmp_path):
    paper = preset("paper")
    assert paper.n_trajectories * paper.n_records == 200_000 and paper.window == 100
    toml = tmp_path / "d.toml"
    toml.write_text(textwrap.dedent("""
        preset = "small"
        seed = 7
        [disturbance]
        noise_power = 0.5
        [forces]
        amplitude = 50.0
        kinds = { step = 2, chirp = 1 }
        [params]
        env_damping = 0.01
        [preprocessing]
        window = 40
    """))
    c = load_config(toml)
    assert (c.seed, c.noise_power, c.amplitude, c.window, c.n_trajectories) == (7, 0.5, 50.0, 40, 8)
    assert c.kinds == (("step", 2.0), ("chirp", 1.0)) and dict(c.params) == {"env_damping": 0.01}
    assert config_from_dict(json.loads(c.to_json())) == c
    toml.write_text("noise_power = -2\n")
    with pytest.raises(UserError, match="noise_power"):
        load_config(toml)


def test_kinds_interleave_by_weight():
    kinds = assign_kinds(tiny(n_trajectories=12, kinds={"step": 2, "sine": 1}))
    assert list(kinds[:6]) == [0, 1, 0, 0, 1, 0] and np.sum(kinds == 0) == 8


# ---- generation ----------------------------------------------------------------------------------
def test_scenarios_share_the_force_and_differ_by_the_disturbance(tiny_data):
    a, c = tiny_data.arrays, tiny_data.config
    assert np.all(a["ideal/T_f"] == np.float32(c.delay)) and np.all(a["ideal/T_b"] == np.float32(c.delay))
    hold = int(round(c.jitter_sample_time / c.dt))
    t_f = a["disturbed/T_f"]
    assert np.all(t_f[:, :hold] == t_f[:, :1]) and np.std(t_f) > 0.005
    assert np.array_equal(a["ideal/F_h"], a["disturbed/F_h"]) and np.array_equal(a["force"], a["ideal/F_h"])
    assert np.max(np.abs(a["force"])) <= c.amplitude * (1 + 1e-5) and np.max(np.abs(a["force"])) > 10
    assert np.std(a["disturbed/M1"] - a["ideal/M1"]) > 0.1
    assert tiny_data.healthy.all()
    assert set(tiny_data.meta["snr_db"]) >= {"M1", "N2", "N1", "M2"}


def test_no_disturbance_means_disturbed_equals_ideal():
    c = tiny(n_trajectories=2, chunk_trajectories=2, jitter_variance=0.0, noise_power=0.0)
    a = simulate_trajectories(c, np.arange(2))
    for name in ("M1", "N2", "N1", "M2", "x_s"):
        np.testing.assert_array_equal(a[f"ideal/{name}"], a[f"disturbed/{name}"])
    snr = SNRAccumulator(c.signals)
    snr.update(a)
    assert snr.result()["M1"] == float("inf")


def test_trajectory_does_not_depend_on_its_chunk(tiny_data):
    c = tiny_data.config
    some = simulate_trajectories(c, np.array([5, 1]), pad_to=4)
    for name in ("ideal/N1", "disturbed/M1", "force", "disturbed/T_f"):
        np.testing.assert_array_equal(some[name], tiny_data.arrays[name][[5, 1]])


# ---- store ---------------------------------------------------------------------------------------
def test_same_config_and_seed_same_bytes(tiny_file, tmp_path):
    again = tmp_path / "again.h5"
    h = dataset.generate_dataset(tiny(), again)
    assert sha(again) == sha(tiny_file) and h == dataset.read_header(tiny_file)[1]["content_hash"]
    other = tmp_path / "other.h5"
    assert dataset.generate_dataset(tiny(seed=4), other) != h


def test_chunked_writing_equals_one_shot(tiny_file, tiny_data, tmp_path):
    c = tiny_data.config
    everything = simulate_trajectories(c, np.arange(c.n_trajectories), pad_to=4)  # 6 padded to 8: new shape
    one = tmp_path / "one_shot.h5"
    h = store.write_dataset(one, c, [(0, everything)], kinds=assign_kinds(c), snr=lambda: tiny_data.meta["snr_db"])
    assert h == tiny_data.meta["content_hash"]
    loaded = dataset.load_dataset(one)
    for name, value in tiny_data.arrays.items():
        np.testing.assert_array_equal(loaded.arrays[name], value)


def test_generate_refuses_to_overwrite(tiny_file):
    with pytest.raises(UserError, match="exists"):
        dataset.generate_dataset(tiny(), tiny_file)


def test_truncated_store_rejected(tiny_file, tmp_path):
    cut = tmp_path / "cut.h5"
    data = tiny_file.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(UserError, match="not a valid teleop-jax dataset"):
        dataset.load_dataset(cut)


def test_corrupt_bytes_rejected(tiny_file, tmp_path):
    bad = tmp_path / "bad.h5"
    data = bytearray(tiny_file.read_bytes())
    with h5py.File(tiny_file, "r") as f:
        offset = f["disturbed/M1"].id.get_chunk_info(2).byte_offset   # inside one compressed chunk
    for i in range(offset + 10, offset + 40):
        data[i] ^= 0xFF
    bad.write_bytes(bytes(data))
    with pytest.raises(UserError, match="corrupt|hash"):
        dataset.load_dataset(bad)


def test_modified_or_mismatched_store_rejected(tiny_file, tmp_path):
    edited = tmp_path / "edited.h5"
    edited.write_bytes(tiny_file.read_bytes())
    with h5py.File(edited, "r+") as f:
        f["ideal/N1"][0, 5] = 123.0
    with pytest.raises(UserError, match="content hash mismatch"):
        dataset.load_dataset(edited)
    dataset.load_dataset(edited, verify=False)  # schema is fine; only the hash check catches it
    with h5py.File(edited, "r+") as f:
        del f["ideal/M2"]
    with pytest.raises(UserError, match="'ideal/M2' is missing"):
        dataset.load_dataset(edited, verify=False)
    with h5py.File(edited, "r+") as f:
        f.attrs["complete"] = False
    with pytest.raises(UserError, match="incomplete"):
        dataset.load_dataset(edited)
    with pytest.raises(UserError, match="does not exist"):
        dataset.load_dataset(tmp_path / "missing.h5")
    plain = tmp_path / "plain.h5"
    with h5py.File(plain, "w") as f:
        f["x"] = np.zeros(3)
    with pytest.raises(UserError, match="format"):
        dataset.load_dataset(plain)


def test_failed_write_leaves_nothing(tiny_data, tmp_path):
    c = tiny_data.config
    first = {k: v[:4] for k, v in tiny_data.arrays.items() if k != "kind"}
    target = tmp_path / "half.h5"
    with pytest.raises(ValueError, match="did not cover"):
        store.write_dataset(target, c, [(0, first)], kinds=assign_kinds(c), snr=dict)
    assert list(tmp_path.iterdir()) == []


# ---- splits, windows, preprocessing ---------------------------------------------------------------
@pytest.fixture(scope="module")
def prepared(tiny_data):
    return tiny_data.prepare()


def _samples(windows, window, n):
    """Timeline sample indices covered by windows."""
    start = windows[:, 0] * n + windows[:, 1]
    return (start[:, None] + np.arange(window)[None]).reshape(-1)


def test_bands_are_contiguous_and_ordered(prepared, tiny_data):
    c, b = tiny_data.config, prepared.splits.bands
    total = c.n_trajectories * c.n_records
    order = [b[f"fold{k}"] for k in range(c.n_folds)] + [b["validation"], b["test"]]
    assert order[0][0] == 0 and order[-1][1] == total
    assert all(x[1] == y[0] for x, y in zip(order, order[1:]))
    assert b["training"] == (0, b["test"][0]) and b["fit"] == (0, b["validation"][0])
    assert abs(b["test"][1] - b["test"][0] - 0.15 * total) <= 1
    assert abs((b["validation"][1] - b["validation"][0]) - 0.10 * b["test"][0]) <= 1


def test_windows_do_not_leak(prepared, tiny_data):
    c, s = tiny_data.config, prepared.splits
    n, w = c.n_records, c.window
    names = [f"fold{k}" for k in range(c.n_folds)] + ["validation", "test"]
    covered = {}
    for name in names:
        win = s.windows[name]
        assert win.shape[0] > 0
        assert np.all(win[:, 1] + w <= n)                       # never crosses into the next trajectory
        samples = _samples(win, w, n)
        lo, hi = s.bands[name]
        assert samples.min() >= lo and samples.max() < hi     # inside its own band
        covered[name] = set(samples.tolist())
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            assert not covered[a] & covered[b], (a, b)
    for k in range(c.n_folds):
        train = set(_samples(s.fold_train(k), w, n).tolist())
        assert not train & covered[f"fold{k}"] and not train & covered["validation"] and not train & covered["test"]
        assert len(train) > 0


def test_window_shapes_and_alignment(prepared, tiny_data):
    c, a = tiny_data.config, tiny_data.arrays
    x, y = prepared.get("test", scaled=False)
    win = prepared.splits.windows["test"]
    assert x.shape == (win.shape[0], c.window, 3) and y.shape == (win.shape[0], 2)
    assert prepared.input_names == ["M1", "N2", "T_d"] and prepared.target_names == ["N1", "M2"]
    for i in (0, len(win) // 2, len(win) - 1):
        traj, start = win[i]
        np.testing.assert_array_equal(x[i, :, 0], a["disturbed/M1"][traj, start:start + c.window])
        np.testing.assert_array_equal(x[i, :, 1], a["disturbed/N2"][traj, start:start + c.window])
        np.testing.assert_allclose(x[i, :, 2], a["disturbed/T_f"][traj, start:start + c.window] - c.delay, atol=1e-7)
        assert y[i, 0] == a["ideal/N1"][traj, start + c.window - 1]
        assert y[i, 1] == a["ideal/M2"][traj, start + c.window - 1]
    xs, ys = prepared.get("fit")
    assert abs(float(np.mean(xs[:, -1, 0]))) < 0.5 and 0.5 < float(np.std(ys[:, 0])) < 2.0
    assert np.all(np.diff(win[:, 1])[np.diff(win[:, 0]) == 0] % c.stride == 0)


def test_scaler_and_outlier_rule_see_only_training_data(tiny_data, prepared):
    c = tiny_data.config
    inputs, targets, *_ = learning_arrays(c, tiny_data.arrays)
    n = c.n_records
    bands = band_bounds(c.n_trajectories * n, c.test_fraction, c.validation_fraction, c.n_folds)
    val_start = bands["validation"][0]
    flat_in, flat_out = inputs.reshape(-1, 3).copy(), targets.reshape(-1, 2).copy()
    flat_in[val_start:] *= 1000.0
    flat_out[val_start:] += 1e4
    again = prepare(flat_in.reshape(inputs.shape), flat_out.reshape(targets.shape), tiny_data.healthy,
                    window=c.window, stride=c.stride)
    np.testing.assert_array_equal(again.input_scaler.mean, prepared.input_scaler.mean)
    np.testing.assert_array_equal(again.target_scaler.scale, prepared.target_scaler.scale)
    np.testing.assert_array_equal(again.outlier_rule.high, prepared.outlier_rule.high)
    # the changed test / validation data now lie far outside the training fences: all dropped there
    assert again.splits.counts()["test"] == 0 and again.outlier_windows["test"] > 0
    flat_in[:val_start] *= 2.0
    moved = prepare(flat_in.reshape(inputs.shape), targets, tiny_data.healthy, window=c.window, stride=c.stride)
    assert not np.allclose(moved.input_scaler.scale, prepared.input_scaler.scale)


def test_diverged_trajectories_give_no_window(tiny_data):
    inputs, targets, *_ = tiny_data.learning_arrays()
    healthy = tiny_data.healthy.copy()
    healthy[0] = False
    p = prepare(inputs, targets, healthy, window=20, stride=3, drop_outliers=False)
    assert all(not np.any(w[:, 0] == 0) for w in p.splits.windows.values())
    assert not np.any(p.splits.fold_train(1)[:, 0] == 0)
    assert p.n_diverged_trajectories == 1


def test_gather_matches_direct_slicing():
    rng = np.random.default_rng(0)
    inputs, targets = rng.normal(size=(3, 30, 2)), rng.normal(size=(3, 30, 1))
    windows = np.array([[0, 0], [2, 20], [1, 5]])
    x, y = gather(inputs, targets, windows, 10)
    np.testing.assert_array_equal(x[1], inputs[2, 20:30])
    np.testing.assert_array_equal(y[2], targets[1, 14])


# ---- CLI and figures -------------------------------------------------------------------------------
def tiny_toml(path) -> Path:
    toml = lambda v: "{ " + ", ".join(f"{a} = {b}" for a, b in v.items()) + " }" if isinstance(v, dict) else json.dumps(v)
    path.write_text("".join(f"{k} = {toml(v)}\n" for k, v in TINY.items()))
    return path


def test_cli_generate_info_and_plot(tmp_path, capsys):
    toml = tiny_toml(tmp_path / "tiny.toml")
    out = tmp_path / "cli.h5"
    figs = tmp_path / "figs"
    assert main(["generate", "--config", str(toml), "--out", str(out), "--plot", str(figs), "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "content hash" in text and "SNR" in text and "kept" in text
    assert (figs / "cli_splits.png").stat().st_size > 10_000 and (figs / "cli_overlay.png").stat().st_size > 10_000
    assert main(["data", "info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["hash_verified"] and info["trajectories"] == 6 and info["windows"]["test"] > 0
    assert info["content_hash"] == dataset.read_header(out)[1]["content_hash"]
    broken = tmp_path / "broken.h5"
    broken.write_bytes(out.read_bytes()[:1000])
    assert main(["data", "info", str(broken)]) == 2
    assert "not a valid teleop-jax dataset" in capsys.readouterr().err


def test_noise_power_sweep(tmp_path, capsys):
    pattern = str(tmp_path / "np{noise_power}.h5")
    toml = tiny_toml(tmp_path / "tiny.toml")
    args = ["generate", "--config", str(toml), "--set", "n_trajectories=4", "--noise-power", "0.01,1",
            "--out", pattern, "--no-progress", "--json"]
    assert main(args) == 0
    results = json.loads(capsys.readouterr().out)
    quiet, loud = (r["snr_db"]["M1"] for r in results)
    assert quiet > loud + 10                  # 100x less noise power: about +20 dB on the inputs
    assert main(args[:-4] + ["--out", str(tmp_path / "x.h5"), "--no-progress"]) == 2  # sweep needs {noise_power}


# ---- sharding --------------------------------------------------------------------------------------
def test_sharded_generation_equals_one_device(tiny_data, tmp_path):
    script = textwrap.dedent(f"""
        import jax, json, sys
        from teleop_jax.data import config_from_dict
        from teleop_jax.data import dataset
        assert len(jax.local_devices()) == 2, jax.local_devices()
        config = config_from_dict(json.loads({tiny_data.config.to_json()!r}))
        print(dataset.generate_dataset(config, sys.argv[1]))
    """)
    # the tests' own XLA flags (conftest.py) too: the same compiler settings give the same numbers
    env = dict(os.environ, XLA_FLAGS=os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    target = tmp_path / "sharded.h5"
    result = subprocess.run([sys.executable, "-c", script, str(target)], env=env, cwd=REPO,
                            capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip().splitlines()[-1] == tiny_data.meta["content_hash"]
    assert sha(target) == sha(tiny_data.path)


def test_two_process_distributed_generation_equals_one_process(tiny_data, tmp_path):
    """Two processes joined by jax.distributed (CPU, Gloo) share the chunks; process 0 writes."""
    import socket

    with socket.socket() as sock:
        sock.bind(("localhost", 0))
        port = sock.getsockname()[1]
    toml = tiny_toml(tmp_path / "tiny.toml")
    target = tmp_path / "multi.h5"
    env = dict(os.environ, JAX_PLATFORMS="cpu")             # with the tests' XLA flags (conftest.py)
    procs = [subprocess.Popen([sys.executable, "-m", "teleop_jax", "generate", "--config", str(toml), "--out",
                               str(target), "--no-progress", "--distributed", "--coordinator", f"localhost:{port}",
                               "--num-processes", "2", "--process-id", str(rank)],
                              env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for rank in (0, 1)]
    outputs = [p.communicate(timeout=240) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1][-1500:] for o in outputs]
    assert tiny_data.meta["content_hash"] in outputs[0][0] and "content hash" not in outputs[1][0]
    assert sha(target) == sha(tiny_data.path)


def test_sweep_with_a_bad_value_fails_before_any_work(tmp_path, capsys):
    out = str(tmp_path / "np{noise_power}.h5")
    assert main(["generate", "--preset", "small", "--noise-power", "1,-1", "--out", out, "--no-progress"]) == 2
    assert "noise_power" in capsys.readouterr().err and list(tmp_path.iterdir()) == []


def test_generate_fails_when_every_trajectory_diverges(tmp_path, capsys):
    toml = tiny_toml(tmp_path / "unstable.toml")
    toml.write_text(toml.read_text() + "\n[params]\nenv_stiffness = 500.0\n")
    code = main(["generate", "--config", str(toml), "--out", str(tmp_path / "u.h5"), "--no-progress"])
    assert code == 2
    assert "diverged" in capsys.readouterr().err
