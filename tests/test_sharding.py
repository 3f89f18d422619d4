"""fit_batch sharded over several devices: the one-device results, on a CPU with 4 forced devices.

The runs are in tests/_sharded_runs.py, each mode in its own process (the number of CPU devices
is fixed when JAX starts): the references on the one default CPU device (no sharding path at all),
the same batches over 4 devices (``XLA_FLAGS=--xla_force_host_platform_device_count=4``), and two
processes of 2 devices each joined by ``jax.distributed.initialize`` (the multi-host layout).

What a sharded run must reproduce: a member's fit depends only on the piece of the batch it is
fitted in (fit_batch's docstring), so with the same pieces the values, chi2, steps, residuals and
status are bit for bit those of the one-device run. The covariance (and so stderr and cond) is
compared to 1e-12 relative: XLA's algebraic simplifier rewrites the covariance's division of the
Jacobian by its column norms (a division by a broadcast) into a multiplication by the reciprocals
in the one-device program, not in the partitioned one, which moves it by a few ulps (measured:
at most 5e-15 relative).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import granjax
from granjax.fit import fit_batch

from . import _sharded_runs as R

ROOT = Path(__file__).resolve().parent.parent
EXACT = (".values", ".chi2", ".n_steps", ".residual", ".status", ".dof", ".ndata", ".converged",
         ".reason_codes")
ROUNDED = (".stderr", ".covariance", ".cond")

# every test here starts processes with several (virtual) devices: minutes of compiles
pytestmark = pytest.mark.slow


def _env(**extra):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    env.pop("XLA_FLAGS", None)
    env.update(extra)
    return env


def _start(out, *mode, env):
    return subprocess.Popen([sys.executable, "-m", "tests._sharded_runs", str(out), *mode],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def _finish(proc, timeout=300):
    text, _ = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, text[-3000:]


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """{"one": ..., "sharded": ..., "process0": ..., "process1": ...}: the saved results."""
    tmp = tmp_path_factory.mktemp("sharding")
    four = _env(XLA_FLAGS="--xla_force_host_platform_device_count=4")
    procs = {"one": _start(tmp / "one.npz", "one", env=_env()),
             "sharded": _start(tmp / "sharded.npz", "sharded", env=four)}
    for p in procs.values():
        _finish(p)
    two, port = _env(XLA_FLAGS="--xla_force_host_platform_device_count=2"), str(_free_port())
    pair = [_start(tmp / f"process{i}.npz", "process", str(i), port, env=two) for i in (0, 1)]
    for p in pair:
        _finish(p)
    names = ["one", "sharded", "process0", "process1"]
    return {k: dict(np.load(tmp / f"{k}.npz")) for k in names}


def _leaves(saved, case):
    return {k.split("/", 1)[1]: v for k, v in saved.items() if k.startswith(case + "/")}


def _layout(saved, case):
    return json.loads(str(saved[f"{case}:sharding"]))


def _assert_same_fits(got, ref, members=slice(None)):
    assert set(got) == set(ref) and any(k.startswith(".values") for k in got)
    for key, want in ref.items():
        have, want = got[key], want[members]
        assert have.shape == want.shape, key
        if key.startswith(EXACT):
            assert np.array_equal(have, want, equal_nan=True), key
        else:
            assert key.startswith(ROUNDED), key
            np.testing.assert_allclose(have, want, rtol=1e-12, atol=0, equal_nan=True, err_msg=key)


@pytest.mark.slow
def test_runs_had_the_devices(runs):
    assert list(runs["one"]["devices"]) == [0]
    assert list(runs["sharded"]["devices"]) == [0, 1, 2, 3]
    assert len(runs["process0"]["devices"]) == 4 == len(runs["process1"]["devices"])


@pytest.mark.slow
def test_sharded_batch_is_the_one_device_fit(runs):
    """64 symmetric Couette fits on 4 devices, pieces of 16 (one per device), against one device
    fitting the same pieces one after the other: same fits, result sharded over all 4."""
    one, sharded = runs["one"], runs["sharded"]
    _assert_same_fits(_leaves(sharded, "sym64"), _leaves(one, "sym64"))
    assert bool(np.all(_leaves(one, "sym64")[".converged"]))
    layout = _layout(sharded, "sym64")
    assert layout["type"] == "NamedSharding" and layout["spec"] == ["batch"]
    assert layout["devices"] == [0, 1, 2, 3]
    assert sorted(s[1:] for s in layout["shards"]) == [[0, 16], [16, 32], [32, 48], [48, 64]]
    assert list(sharded["sym64:batch_shape"]) == [64]
    assert _layout(one, "sym64")["type"] == "SingleDeviceSharding"


@pytest.mark.slow
def test_device_subset(runs):
    """devices=[d2, d3] of 4: two pieces of 16 per device, the result on those two only."""
    _assert_same_fits(_leaves(runs["sharded"], "sym64_sub"), _leaves(runs["one"], "sym64"))
    layout = _layout(runs["sharded"], "sym64_sub")
    assert layout["devices"] == [2, 3] and layout["spec"] == ["batch"]
    assert sorted(s[1:] for s in layout["shards"]) == [[0, 32], [32, 64]]


def test_batch_not_divisible_by_devices(runs):
    """61 members on devices=4: 3 padded members, dropped again; a NamedSharding needs equal
    shards, so the 61 are replicated over the 4 devices."""
    _assert_same_fits(_leaves(runs["sharded"], "os61"), _leaves(runs["one"], "os61"))
    assert list(runs["sharded"]["os61:batch_shape"]) == [61]
    layout = _layout(runs["sharded"], "os61")
    assert layout["devices"] == [0, 1, 2, 3] and layout["spec"] == []
    assert all(s[1:] == [0, 61] for s in layout["shards"])


@pytest.mark.slow
def test_auto_pieces_under_jit(runs):
    """The 61 members with chunk_size "auto" on all 4 devices, fit_batch traced inside jax.jit:
    pieces of ceil(61/4) = 16 again, so the same fits."""
    _assert_same_fits(_leaves(runs["sharded"], "os61_jit"), _leaves(runs["one"], "os61"))
    layout = _layout(runs["sharded"], "os61_jit")
    assert layout["devices"] == [0, 1, 2, 3] and layout["spec"] == []


def test_two_processes(runs):
    """Two processes of 2 CPU devices (jax.distributed): each places and fits only the shards of
    its own devices, and they are the one-device fits of those members; process_allgather
    (tiled) gives every process all 64."""
    ref = _leaves(runs["one"], "sym64")
    for i, members in ((0, slice(0, 32)), (1, slice(32, 64))):
        saved = runs[f"process{i}"]
        _assert_same_fits(_leaves(saved, "sym64"), ref, members)
        _assert_same_fits(_leaves(saved, "sym64_gathered"), ref)
        layout = _layout(saved, "sym64")
        assert len(layout["devices"]) == 4 and len(layout["shards"]) == 2
        assert sorted(s[1:] for s in layout["shards"]) == [[members.start, members.start + 16],
                                                           [members.start + 16, members.stop]]


@pytest.mark.slow
def test_devices_argument():
    """On the one default CPU device: devices=None, 1 and [that device] all take the unsharded
    path (the same fits, one device); impossible selections are ParameterErrors."""
    args = R.batch(6, "one_sided", seed=4)
    ref = fit_batch(R.ONE_SIDED, R.params(), args)
    for devices in (1, jax.devices(), (jax.devices()[0],)):
        got = fit_batch(R.ONE_SIDED, R.params(), args, devices=devices)
        assert all(np.array_equal(a, b, equal_nan=True)
                   for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(ref)))
        assert got.values["lam"].sharding.device_set == {jax.devices()[0]}
    for bad in (0, len(jax.devices()) + 1, True, "cpu", [], ["cpu"], [jax.devices()[0]] * 2):
        with pytest.raises(granjax.ParameterError, match="devices"):
            fit_batch(R.ONE_SIDED, R.params(), args, devices=bad)


@pytest.mark.slow
def test_scene_batches_use_every_device(tmp_path):
    """A profile table fitted by fit_scene on 4 forced devices: its chunks run on 3 devices at
    once (sharded); the fitted values are bit for bit the one-device fit (each device fits the
    same chunks of the same size as one device would), the rest to 1e-12 relative."""
    one, four = tmp_path / "one.npz", tmp_path / "four.npz"
    procs = [subprocess.Popen([sys.executable, "-m", "tests._scene_sharded", str(path)], cwd=ROOT,
                              env=_env(**extra), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for path, extra in ((one, {}), (four, {"XLA_FLAGS": "--xla_force_host_platform_device_count=4"}))]
    for proc in procs:
        _finish(proc)
    a, b = np.load(one), np.load(four)
    assert int(a["devices"]) == 1 and int(a["sharded"]) == 0
    assert int(b["devices"]) == 4 and int(b["sharded"]) >= 1
    assert set(a.files) == set(b.files) and len(a["lam"]) == 40
    assert set(a["status"]) <= {"converged", "at_bound"}
    for name in ("log_v0", "lam", "lam_star", "n_points", "dof", "converged"):
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    # error bars, chi2 and the observables come out of the partitioned program's post
    # quantities, where XLA orders a few sums and one division differently (measured: 1e-14)
    for name in set(a.files) - {"devices", "sharded", "status"}:
        np.testing.assert_allclose(a[name], b[name], rtol=1e-12, atol=0, err_msg=name)
    assert list(a["status"]) == list(b["status"])
