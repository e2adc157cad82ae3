"""Sweeps across processes (covg_jax/distributed.py, docs/scaling.md), run for real: two local
processes on the loopback address with the gloo CPU collectives form a 2-process JAX cluster."""

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from covg_jax import distributed as dist

SWEEP = ["sweep", "paper_sim", "--controller", "ibvs", "--plot-episodes", "0"]


def _env() -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)  # one CPU device per process
    return env


def _covg(args, **kw):
    return subprocess.Popen([sys.executable, "-m", "covg_jax.cli", *args], env=_env(), text=True, **kw)


def _one_then_two_processes(common: list, tmp_path, timeout: int) -> None:
    """``covg COMMON`` in one process into tmp_path/one, then in two joined processes into
    tmp_path/two; both succeed and process 1 says it left the writing to process 0."""
    one = _covg(common + ["--out", str(tmp_path / "one")], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, err = one.communicate(timeout=timeout)
    assert one.returncode == 0, err[-2000:]
    port = dist.free_port()
    multi = common + ["--out", str(tmp_path / "two"), "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                      "--distributed-timeout", "120"]
    procs = [_covg(multi + ["--process-id", str(i)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp_path) for i in (1, 0)]
    outs = [p.communicate(timeout=timeout) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1][-2000:] for o in outs]
    assert "process 1: done" in outs[0][0]


def _rows(path: Path) -> list[dict]:
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_settings_from_flags_environment_and_slurm():
    s = dist.settings_from(environ={})
    assert not s.enabled and s.num_processes == 1
    s = dist.settings_from(environ={"COVG_COORDINATOR": "h:1", "COVG_NUM_PROCESSES": "4", "COVG_PROCESS_ID": "3"})
    assert (s.coordinator, s.num_processes, s.process_id, s.timeout_s) == ("h:1", 4, 3, dist.DEFAULT_TIMEOUT_S)
    s = dist.settings_from(environ={"COVG_COORDINATOR": "h:1", "SLURM_NTASKS": "2", "SLURM_PROCID": "1"})
    assert (s.num_processes, s.process_id) == (2, 1)
    s = dist.settings_from("a:2", 2, 0, 7, environ={"COVG_COORDINATOR": "h:1", "COVG_NUM_PROCESSES": "9"})
    assert (s.coordinator, s.num_processes, s.timeout_s) == ("a:2", 2, 7)  # flags win
    for kw, needle in ((dict(num_processes=2, process_id=2, coordinator="h:1"), "--process-id: process id 2 outside [0, 2)"),
                       (dict(num_processes=2), "need a coordinator"), (dict(num_processes=0), "at least 1"),
                       (dict(num_processes=2, coordinator="h:1", timeout_s=0), "timeout 0 s")):
        with pytest.raises(dist.DistributedError, match=needle.replace("[", r"\[").replace("(", r"\(").replace(")", r"\)")):
            dist.settings_from(environ={}, **kw)
    with pytest.raises(dist.DistributedError, match="invalid literal"):
        dist.settings_from(environ={"COVG_NUM_PROCESSES": "two"})



def test_a_lost_peer_restated_by_an_outer_layer_carries_that_layers_outcome_alone():
    # the ES (or a training stage) loses a peer inside a sweep it called: the line names the lost
    # process once and says what was checkpointed, not the sweep's "no outputs written"
    inner = dist.LostProcess("process 0 of 2: lost process 1 (Gloo AllGather failed); stopping, no outputs written", (1,),
                             "process 0 of 2: lost process 1 (Gloo AllGather failed)")
    outer = dist.restate(inner, "stopping; generation 2 is checkpointed: --resume continues there")
    assert str(outer) == "process 0 of 2: lost process 1 (Gloo AllGather failed); stopping; generation 2 is checkpointed: --resume continues there"
    assert outer.missing == (1,) and dist.restate(outer, "x").head == inner.head
    assert dist.LostProcess("m", (0,)).head == "m"

# slow tier (the CI run's 20-minute rule): two processes each compile the closed loop (~80-120 s); the
# fast suite keeps two real processes that join and exit, one that never joins, one killed
@pytest.mark.slow
def test_two_process_sweep_equals_the_one_process_sweep(tmp_path):
    """The same 6 scenes (IBVS, 20 steps): per_scene.csv from 2 processes has the single process's
    outcomes exactly and its continuous figures to float32 round-off; process 1 writes nothing."""
    _one_then_two_processes(SWEEP + ["--scenes", "6", "--steps", "20", "--no-progress"], tmp_path, 600)
    a, b = _rows(tmp_path / "one" / "per_scene.csv"), _rows(tmp_path / "two" / "per_scene.csv")
    assert len(a) == len(b) == 6
    exact = ("scene", "valid", "success", "collision", "stall", "lost", "steps", "reason", "oracle_solvable", "reached_goal")
    for ra, rb in zip(a, b):
        assert {k: ra[k] for k in exact} == {k: rb[k] for k in exact}
        for k in ra:
            if k not in exact and ra[k] not in ("", "inf", "nan"):
                np.testing.assert_allclose(float(rb[k]), float(ra[k]), rtol=2e-5, atol=1e-5, err_msg=k)
    import json

    assert json.loads((tmp_path / "two" / "summary.json").read_text())["processes"] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["one", "two"]  # nothing else written, no partial folder


JOIN_AND_EXIT = """
import sys
from covg_jax import distributed as dist
dist.BEAT_S = 0.0  # a heartbeat always inside a key-value call: the widest window for the exit race
dist.initialize(dist.settings_from(sys.argv[1], 2, int(sys.argv[2]), 60, environ={}))
import jax
print(jax.process_count())
"""


def test_two_processes_that_join_and_exit_at_once_both_exit_cleanly():
    """Exit races (each aborted a finished run with SIGABRT, seen in CI): the heartbeat thread
    caught in a key-value call while the interpreter finalizes (``FATAL: exception not
    rethrown``; 10 of 10 such runs before the fix), and the service stopped under the other
    process's shutdown reply (3 of 12 runs). Four runs with a heartbeat that never rests."""
    for _ in range(4):
        port = dist.free_port()
        procs = [subprocess.Popen([sys.executable, "-c", JOIN_AND_EXIT, f"127.0.0.1:{port}", str(i)], env=_env(), text=True,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE) for i in (0, 1)]
        outs = [p.communicate(timeout=120) for p in procs]
        assert [p.returncode for p in procs] == [0, 0], [o[1][-1500:] for o in outs]
        assert [o[0].strip() for o in outs] == ["2", "2"]


def test_a_process_that_never_joins_is_a_one_line_error(tmp_path):
    p = _covg(SWEEP + ["--scenes", "2", "--steps", "5", "--out", str(tmp_path / "o"), "--coordinator", f"127.0.0.1:{dist.free_port()}",
                       "--num-processes", "2", "--process-id", "0", "--distributed-timeout", "3"],
              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t0 = time.time()
    _, err = p.communicate(timeout=120)
    assert p.returncode == 3 and time.time() - t0 < 60
    lines = [x for x in err.splitlines() if x.startswith("error:")]
    assert len(lines) == 1 and "could not join the run" in lines[0] and "within 3 s" in lines[0], err[-1500:]
    assert not (tmp_path / "o").exists()


# slow (~1.5 min: two compiles and a killed run); the 2-process sweep above runs in the default suite
@pytest.mark.slow
def test_killing_one_process_stops_the_other_and_keeps_the_previous_outputs(tmp_path):
    out = tmp_path / "sweep"
    first = _covg(SWEEP + ["--scenes", "2", "--steps", "10", "--out", str(out), "--no-progress"],
                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    assert first.wait(timeout=600) == 0
    before = (out / "per_scene.csv").read_text()
    port, timeout = dist.free_port(), 30
    base = SWEEP + ["--scenes", "16", "--steps", "600", "--out", str(out), "--coordinator", f"127.0.0.1:{port}",
                    "--num-processes", "2", "--distributed-timeout", str(timeout)]
    errf = open(tmp_path / "p0.err", "w")
    p0 = _covg(base + ["--process-id", "0"], stdout=subprocess.DEVNULL, stderr=errf)
    p1 = _covg(base + ["--process-id", "1", "--no-progress"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.time()
    while time.time() - t0 < 400:  # wait until the sweep is under way (the bar past 0)
        lines = (tmp_path / "p0.err").read_text().replace("\r", "\n").splitlines()
        last = lines[-1] if lines else ""
        if "/9.60k" in last and not any(s in last for s in (" 0/9.60k", "0.00/9.60k", "9.60k/9.60k")):
            break
        assert p0.poll() is None and p1.poll() is None, (tmp_path / "p0.err").read_text()[-1500:]
        time.sleep(0.3)
    p1.send_signal(signal.SIGKILL)
    t_kill = time.time()
    rc = p0.wait(timeout=timeout + 60)
    took = time.time() - t_kill
    errf.close()
    err = [x for x in (tmp_path / "p0.err").read_text().replace("\r", "\n").splitlines() if x.startswith("error:")]
    assert rc == 3 and took < timeout, (rc, took, err)
    assert len(err) == 1 and "lost process 1" in err[0], err
    assert (out / "per_scene.csv").read_text() == before  # the previous complete set
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


ES_FILE = """description: a tiny ES run for the two-process test
families: [random]
es: {what: constant, generations: 2, population: 2, scenes: 4, val_scenes: 2, val_every: 1, shaping: centered}
"""


# slow tier: three processes each compile the closed loop (~2-3 min on 2 cores)
@pytest.mark.slow
def test_two_process_es_equals_the_one_process_es(tmp_path):
    """The evolution strategy across 2 processes (each member's episodes split over both, the
    fitness gathered to both): the same theta as in one process to float32 round-off, the same
    history rows; process 1 writes nothing but the shared checkpoints."""
    import json

    f = tmp_path / "es.yaml"
    f.write_text(ES_FILE)
    _one_then_two_processes(["train", str(f), "--set", "sim.steps=20", "--no-progress"], tmp_path, 900)
    ta = json.loads((tmp_path / "one" / "theta.json").read_text())
    tb = json.loads((tmp_path / "two" / "theta.json").read_text())
    assert ta["generation"] == tb["generation"] == 2
    np.testing.assert_allclose(tb["theta"], ta["theta"], rtol=1e-4, atol=1e-5)
    ha = [json.loads(x) for x in (tmp_path / "one" / "history.jsonl").read_text().splitlines()]
    hb = [json.loads(x) for x in (tmp_path / "two" / "history.jsonl").read_text().splitlines()]
    assert [h["generation"] for h in ha] == [h["generation"] for h in hb] == [0, 1, 2]
    for a, b in zip(ha, hb):
        for k in ("fitness_mean", "val_success", "val_reward"):
            if k in a:
                np.testing.assert_allclose(b[k], a[k], rtol=1e-4, atol=1e-5, err_msg=k)
    assert (tmp_path / "two" / "bundle" / "manifest.json").exists()
