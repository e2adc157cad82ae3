"""Training across processes (covg_jax/learn/train.py, covg_jax/distributed.py, docs/scaling.md),
run for real: two local processes on the loopback address (gloo collectives) against one."""

import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from covg_jax import distributed as dist
from covg_jax.learn.checkpoint import Checkpointer

REPO = Path(__file__).resolve().parent.parent

# critic TD in float64 on a tiny closed loop; batches (7 slots, 3 validation windows, 3 scenes)
# that do not divide by 2, so the dead-slot padding of the split is exercised
CONFIG = """\
base: paper_sim
overrides:
  lidar.num_beams: 31
  controller.horizon: 4
  sim.map_batch: 4
train:
  mode: critic
  seed: 0
  train_seed: 11
  val_seed: 12
  collect_scenes: 3
  collect_steps: 8
  collect_stride: 4
  val_scenes: 3
  val_batch: 3
  val_window: 2
  val_every: {val_every}
  critic:
    dtype: float64
    updates: {updates}
    batch: 7
    window: 1
    inner_steps: 2
  checkpoint_every: {every}
  keep: 4
"""


def _env(**extra):
    env = dict(os.environ, JAX_PLATFORMS="cpu", **extra)
    env.pop("XLA_FLAGS", None)  # one CPU device per process
    return env


def _covg(args, env, **kw):
    return subprocess.Popen([sys.executable, "-m", "covg_jax.cli", *args], env=env, text=True, **kw)


def _ok(p, timeout=900):
    out, err = p.communicate(timeout=timeout)
    assert p.returncode == 0, (err or "")[-2500:]
    return out


def _two(args, env, port, timeout_s=120, cwds=None, **kw):
    """Processes 1 and 0 of a 2-process run (in that order); ``cwds``: a working directory each."""
    multi = args + ["--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--distributed-timeout", str(timeout_s)]
    return [_covg(multi + ["--process-id", str(i)], env, **(dict(kw, cwd=cwds[i]) if cwds else kw)) for i in (1, 0)]


def _params(out: Path, step: int) -> dict:
    names, arrays, _ = Checkpointer(out / "critic" / "ckpt").restore_arrays(step)
    return {n: a for n, a in zip(names, arrays) if n.startswith("['params']")}


def _max_diff(a: dict, b: dict) -> float:
    assert a.keys() == b.keys() and a
    return max(float(np.max(np.abs(a[k] - b[k]))) for k in a)


def test_gradients_through_the_slot_split_equal_one_device():
    """The split of the slots over devices (shard_map, padded with dead slots) gives the
    single-device gradient with respect to the replicated parameters: the transpose sums the
    devices' parts exactly once. Three host devices, seven slots (one dead pad)."""
    code = textwrap.dedent("""
        import jax, jax.numpy as jnp, numpy as np
        jax.config.update("jax_enable_x64", True)
        from covg_jax.learn.train import sharded_map, pad_dead, padded
        from covg_jax.sim.episode import scene_mesh
        mesh = scene_mesh()
        assert mesh.size == 3
        x = jnp.linspace(0.1, 2.0, 7)
        (xp,), alive = pad_dead((x,), jnp.ones(7, bool), padded(7, mesh.size))
        assert xp.shape == (9,) and alive.tolist() == [True] * 7 + [False] * 2
        f = lambda p, xi: jax.lax.cond(xi > 1.0, lambda: jnp.sin(p * xi), lambda: p * xi ** 2)
        def split(p):
            y = sharded_map(lambda pp, xa: f(pp, xa[0]) * xa[1], mesh, p, (xp, alive.astype(xp.dtype)), 2)
            return jnp.sum(y ** 2)
        one = lambda p: jnp.sum(jax.vmap(lambda xi: f(p, xi))(x) ** 2)
        p = jnp.asarray(0.7)
        g_split, g_one = jax.jit(jax.grad(split))(p), jax.grad(one)(p)
        assert abs(float(g_split - g_one)) < 1e-12 * abs(float(g_one)), (g_split, g_one)
        print("ok", float(g_split), float(g_one))
    """)
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="--xla_force_host_platform_device_count=3")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.startswith("ok"), r.stderr[-2000:]


def test_an_out_folder_not_shared_by_every_process_is_a_one_line_error(tmp_path):
    """A relative --out from two working directories (as a host-local disk would be): both
    processes stop before any work, exit 3, with the same line naming process 1 and its folder;
    an --out process 0 cannot create stops both at once with that reason."""
    cfg = tmp_path / "t.yaml"
    cfg.write_text(CONFIG.format(updates=2, every=1, val_every=1))
    for d in ("a", "b"):
        (tmp_path / d).mkdir()
    procs = _two(["train", str(cfg), "--out", "run", "--no-progress"], _env(), dist.free_port(), 60,
                 cwds=(tmp_path / "a", tmp_path / "b"), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    errs = [p.communicate(timeout=300)[1] for p in procs]
    assert [p.returncode for p in procs] == [3, 3], errs
    for i, err in zip((1, 0), errs):
        line = err.strip().splitlines()[-1]
        assert line.startswith(f"error: process {i} of 2: --out run: not the same folder on every process (process 1 does not see"), err
        assert str(tmp_path / "b" / "run") in line and "a filesystem every host sees" in line
    assert not (tmp_path / "a" / "run" / "run.json").exists() and not (tmp_path / "a" / "run" / ".covg-shared-folder").exists()
    assert not (tmp_path / "b" / "run").exists()
    (tmp_path / "a" / "file").write_text("")  # an --out process 0 cannot create: every process says so at once
    procs = _two(["train", str(cfg), "--out", str(tmp_path / "a" / "file" / "run"), "--no-progress"], _env(), dist.free_port(), 60,
                 stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    errs = [p.communicate(timeout=300)[1] for p in procs]
    assert [p.returncode for p in procs] == [3, 3], errs
    for i, err in zip((1, 0), errs):
        assert f"error: process {i} of 2: --out {tmp_path / 'a' / 'file' / 'run'}: process 0 cannot write there (" in err, err


# slow (~200 s on 2 cores: four training processes, each compiling its program): the slot split's
# gradient (above) and the 2-process sweep (tests/test_distributed.py) stay in the default suite
@pytest.mark.slow
def test_two_process_training_update_equals_one_process_and_resumes_in_one(tmp_path):
    """One critic update (float64) from 2 processes equals the 1-process update to 1e-6; the
    2-process checkpoint resumes in 1 process and gives the uninterrupted run's second update."""
    cfg = tmp_path / "t.yaml"
    cfg.write_text(CONFIG.format(updates=2, every=1, val_every=1))
    env = _env(COVG_CACHE_DIR=str(tmp_path / "xla_cache"))
    one = tmp_path / "one"
    _ok(_covg(["train", str(cfg), "--out", str(one), "--no-progress"], env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE))
    two = tmp_path / "two"
    procs = _two(["train", str(cfg), "--out", str(two), "--no-progress", "--stop-after", "1"], env, dist.free_port(),
                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp_path)
    outs = [_ok(p) for p in procs]
    assert "process 1: done" in outs[0] and '"processes": 2' in outs[1]
    assert Checkpointer(two / "critic" / "ckpt").scan()[0] == [1]  # written once, at the stop
    d1 = _max_diff(_params(one, 1), _params(two, 1))
    assert d1 <= 1e-6, d1
    assert _max_diff(_params(one, 1), _params(one, 2)) > 1e-4  # the updates move the critic
    _ok(_covg(["train", str(cfg), "--out", str(two), "--resume", "--no-progress"], env, stdout=subprocess.DEVNULL,
              stderr=subprocess.PIPE))
    d2 = _max_diff(_params(one, 2), _params(two, 2))
    assert d2 <= 1e-6, d2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["one", "t.yaml", "two", "xla_cache"]


# slow (~3 min: two killed runs and their resumes)
@pytest.mark.slow
@pytest.mark.parametrize("victim, sig", [(0, signal.SIGKILL), (1, signal.SIGKILL), (1, signal.SIGSTOP)])
def test_a_lost_process_stops_training_and_the_resume_loses_no_completed_update(tmp_path, victim, sig):
    """Kill one of 2 training processes mid-stage (process 0 also starts the run's coordination
    service), or stop it (SIGSTOP: a hang, which no collective reports; the heartbeat watch does
    after the timeout): the survivor exits 3 in bounded time with one line naming the lost process,
    having checkpointed the last completed update (the periodic checkpoint would be none: every
    1000 updates): at least every update process 0's bar showed before the kill, its history
    rows complete; the resume in 1 process runs exactly the remaining updates.

    (Not compared with an uninterrupted run: over tens of updates the float64 round-off of a
    different device count grows through the closed loop's active-set changes, ~1e-16 at
    update 10, ~1e-10 at 50, O(1e-2) at 80: the 2-process update itself is checked above.)"""
    cfg = tmp_path / "t.yaml"
    n = 150
    cfg.write_text(CONFIG.format(updates=n, every=1000, val_every=1000))
    env = _env(COVG_CACHE_DIR=str(tmp_path / "xla_cache"))
    out, timeout = tmp_path / "run", 30
    errs = [open(tmp_path / f"p{i}.err", "w") for i in (1, 0)]
    base = ["train", str(cfg), "--out", str(out), "--coordinator", f"127.0.0.1:{dist.free_port()}", "--num-processes", "2",
            "--distributed-timeout", str(timeout)]
    p1, p0 = (_covg(base + ["--process-id", str(i)], env, stdout=subprocess.DEVNULL, stderr=fh) for i, fh in zip((1, 0), errs))
    t0 = time.time()
    seen = 0
    while time.time() - t0 < 400:  # until the stage is under way (process 0's bar past 10 updates)
        done = re.findall(rf"(\d+)/{n} ", (tmp_path / "p0.err").read_text())
        seen = int(done[-1]) if done else 0
        if 10 <= seen < n - 30:
            break
        assert p0.poll() is None and p1.poll() is None, (tmp_path / "p0.err").read_text()[-1500:]
        time.sleep(0.2)
    killed, survivor = (p0, p1) if victim == 0 else (p1, p0)
    killed.send_signal(sig)
    t_kill = time.time()
    try:
        rc = survivor.wait(timeout=timeout + 60)
    finally:
        killed.kill()
    took = time.time() - t_kill
    for fh in errs:
        fh.close()
    text = (tmp_path / f"p{1 - victim}.err").read_text().replace("\r", "\n")
    err = [x for x in text.splitlines() if x.startswith("error:")]
    assert rc == 3 and took < (timeout if sig == signal.SIGKILL else timeout + 15), (rc, took, err)
    assert len(err) == 1 and f"lost process {victim}" in err[0] and "checkpointed critic update" in err[0], err
    assert sig == signal.SIGKILL or "silent for 30 s" in err[0]
    assert "Check failure" not in text and "Terminating process" not in text  # not JAX's abort
    step = int(err[0].split("checkpointed critic update ")[1].split(",")[0])
    assert Checkpointer(out / "critic" / "ckpt").scan()[0] == [step] and seen <= step < n
    import json

    rows = [json.loads(x) for x in (out / "critic" / "history.jsonl").read_text().splitlines()]
    assert [r["update"] for r in rows] == list(range(step + 1))
    summary = json.loads(_ok(_covg(["train", str(cfg), "--out", str(out), "--resume", "--no-progress"], env,
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE)).split("\nwrote ")[0])
    assert summary["stages"]["critic"]["updates"] == n and summary["stages"]["critic"]["updates_run"] == n - step
    assert np.isfinite(np.concatenate([a.ravel() for a in _params(out, n).values()])).all()
