"""SIGKILL a ``covg train`` run mid-way, resume it, and compare it with an uninterrupted run.

    PYTHONPATH=. python experiments/kill_resume_train.py [--config configs/train_tiny.yaml]
        [--kill-at critic:2 critic:4:write rbf:2] [--delay 0] [--parallel] [--work DIR] [--keep-work]

1. ``covg train CONFIG --out A`` runs to completion (a subprocess);
2. ``covg train CONFIG --out B`` runs as a subprocess; the script watches ``B/<stage>/ckpt/`` and
   sends SIGKILL as soon as checkpoint ``<step>`` of the first ``--kill-at`` point has appeared (after
   ``--delay`` seconds more), and checks that the process died by signal 9. A point
   ``STAGE:STEP:write`` kills while that checkpoint is being written (its temporary
   ``<step>.orbax-checkpoint-tmp*`` folder exists), leaving a half-written checkpoint behind;
3. ``covg train CONFIG --out B --resume`` continues; with more ``--kill-at`` points this resume is
   killed the same way at the next one, and so on; the last resume runs to completion;
4. A and B are compared: the final parameters (``train.final_params``, what ``covg export``
   bundles), the newest checkpoint of every stage leaf by leaf (parameters, optimizer state, target
   critic, PRNG key, step), and the learning curves ``curves_<stage>.csv`` and
   ``<stage>/history.jsonl`` row by row (every column but ``wall_s``).

Bit-identical results are expected (max abs difference 0). The last line printed is one JSON
object of figures; the exit status is 0 when everything matched, 1 otherwise.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def train_cmd(config: str | Path, out: str | Path, resume: bool = False) -> list[str]:
    cmd = [sys.executable, "-m", "covg_jax.cli", "train", str(config), "--out", str(out), "--no-progress"]
    return cmd + (["--resume"] if resume else [])


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def _steps(ckpt_dir: Path) -> list[int]:
    if not ckpt_dir.is_dir():
        return []
    return sorted(int(p.name) for p in ckpt_dir.iterdir() if p.is_dir() and p.name.isdigit())


def _partial(ckpt_dir: Path) -> list[str]:
    if not ckpt_dir.is_dir():
        return []
    return sorted(p.name for p in ckpt_dir.iterdir() if ".orbax-checkpoint-tmp" in p.name)


def snapshot(out: Path, stages: tuple[str, ...]) -> dict:
    """What a killed run left behind: finished and partial checkpoints, rows of history / CSV."""
    snap = {}
    for s in stages:
        h = out / s / "history.jsonl"
        c = out / f"curves_{s}.csv"
        snap[s] = {
            "checkpoints": _steps(out / s / "ckpt"),
            "partial": _partial(out / s / "ckpt"),
            "history_last_update": max((json.loads(x)["update"] for x in h.read_text().splitlines() if x.strip()), default=None) if h.exists() else None,
            "csv_rows": max(len(c.read_text().splitlines()) - 1, 0) if c.exists() else 0,
        }
    return snap


def run_to_end(cmd: list[str], log: Path, timeout: float) -> dict:
    t0 = time.perf_counter()
    with open(log, "w") as fh:
        rc = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, env=_env(), cwd=ROOT, timeout=timeout).returncode
    return {"rc": rc, "wall_s": round(time.perf_counter() - t0, 2)}


def run_and_kill(cmd: list[str], out: Path, stage: str, step: int, stages: tuple[str, ...], log: Path,
                 delay: float = 0.0, timeout: float = 900.0, poll_s: float = 0.002, during_write: bool = False) -> dict:
    """Start ``cmd``; once ``out/<stage>/ckpt/<step>/`` exists (and ``delay`` s later) send SIGKILL.
    With ``during_write``, as soon as the temporary folder of that checkpoint's write exists.

    Raises RuntimeError when the run ends (or times out) before that checkpoint appears."""
    ckdir = out / stage / "ckpt"
    watch = ckdir / str(step)
    prefix = f"{step}.orbax-checkpoint-tmp"

    def writing() -> bool:
        try:
            return any(n.startswith(prefix) for n in os.listdir(ckdir))
        except FileNotFoundError:
            return False

    t0 = time.perf_counter()
    with open(log, "w") as fh:
        proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=_env(), cwd=ROOT)
        try:
            while not (watch.is_dir() or (during_write and writing())):
                if proc.poll() is not None:
                    raise RuntimeError(f"{' '.join(cmd)} ended (rc {proc.returncode}) before {watch} appeared; see {log}")
                if time.perf_counter() - t0 > timeout:
                    raise RuntimeError(f"{watch} did not appear within {timeout} s")
                time.sleep(poll_s)
            t_seen = time.perf_counter() - t0
            missed_write = during_write and watch.is_dir()  # the write had finished when it was seen
            if delay > 0:
                time.sleep(delay)
            alive_at_kill = proc.poll() is None
            os.kill(proc.pid, signal.SIGKILL)
            rc = proc.wait(timeout=60)
        except BaseException:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            raise
    killed = rc == -signal.SIGKILL
    return {"stage": stage, "after_checkpoint": step, "during_write": during_write, "missed_write": missed_write,
            "delay_s": delay, "seen_at_s": round(t_seen, 2),
            "alive_at_kill": alive_at_kill, "rc": rc, "killed_by_signal": -rc if rc < 0 else None, "sigkill": killed,
            "left_behind": snapshot(out, stages), "wall_s": round(time.perf_counter() - t0, 2)}


# --------------------------------------------------------------------------------------------
# Comparison
# --------------------------------------------------------------------------------------------


def _max_abs_diff(a, b) -> float:
    import numpy as np

    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        return float("inf")
    if a.size == 0:
        return 0.0
    if a.dtype == bool or b.dtype == bool or not (np.issubdtype(a.dtype, np.number) and np.issubdtype(b.dtype, np.number)):
        return 0.0 if np.array_equal(a, b) else float("inf")
    return float(np.max(np.abs(a.astype(np.float64) - b.astype(np.float64)), initial=0.0))


def _read_rows(path: Path) -> tuple[list[str], list[dict]]:
    if not path.exists():
        return [], []
    with open(path, newline="") as fh:
        r = csv.DictReader(fh)
        return list(r.fieldnames or []), list(r)


def _num(x):
    try:
        return float(x)
    except (TypeError, ValueError):
        return None


def compare_rows(a: list[dict], b: list[dict], skip=("wall_s",)) -> dict:
    """Row-by-row comparison of two learning curves (lists of dicts), ignoring ``skip`` columns."""
    identical = len(a) == len(b)
    diff = 0.0 if identical else float("inf")
    for ra, rb in zip(a, b):
        ka = [k for k in ra if k not in skip]
        kb = [k for k in rb if k not in skip]
        if ka != kb:
            identical, diff = False, float("inf")
            continue
        for k in ka:
            if ra[k] != rb[k]:
                identical = False
                xa, xb = _num(ra[k]), _num(rb[k])
                diff = max(diff, abs(xa - xb) if xa is not None and xb is not None else float("inf"))
    return {"rows_a": len(a), "rows_b": len(b), "identical": identical, "max_abs_diff": diff}


def compare_runs(a: Path, b: Path) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    from covg_jax.learn import train
    from covg_jax.learn.checkpoint import Checkpointer

    res: dict = {"stages": {}}
    _, tc = train.load_run_config(a)
    _, pa, ia = train.final_params(a)[1:]
    _, pb, ib = train.final_params(b)[1:]
    la, lb = jax.tree_util.tree_leaves(pa), jax.tree_util.tree_leaves(pb)
    res["final_params"] = {"from": [ia, ib], "leaves": len(la),
                           "max_abs_diff": max((_max_abs_diff(x, y) for x, y in zip(la, lb)), default=0.0) if len(la) == len(lb) else float("inf"),
                           "bit_identical": len(la) == len(lb) and all(x.dtype == y.dtype and (x == y).all() for x, y in zip(map(_np, la), map(_np, lb)))}
    for stage in tc.stages():
        st: dict = {}
        with Checkpointer(a / stage / "ckpt") as ca, Checkpointer(b / stage / "ckpt") as cb:
            sa, na, _ = ca.restore_latest(None)
            sb, nb, _ = cb.restore_latest(None)
        st["checkpoint_steps"] = [int(sa), int(sb)]
        st["checkpoint_leaves"] = [len(na), len(nb)]
        same_names = sorted(na) == sorted(nb)
        st["state_max_abs_diff"] = max((_max_abs_diff(na[k], nb[k]) for k in na), default=0.0) if same_names else float("inf")
        st["state_bit_identical"] = same_names and sa == sb and all(
            na[k].dtype == nb[k].dtype and na[k].shape == nb[k].shape and (na[k] == nb[k]).all() for k in na)
        ha, ra = _read_rows(a / f"curves_{stage}.csv")
        hb, rb = _read_rows(b / f"curves_{stage}.csv")
        st["csv"] = {"header_same": ha == hb, **compare_rows(ra, rb)}
        ups = [r.get("update") for r in rb]
        st["csv"]["duplicate_updates_b"] = len(ups) - len(set(ups))
        hist = [[json.loads(x) for x in (d / stage / "history.jsonl").read_text().splitlines() if x.strip()] for d in (a, b)]
        st["history"] = compare_rows(*hist)
        res["stages"][stage] = st
    ok = res["final_params"]["bit_identical"] and all(
        s["state_bit_identical"] and s["csv"]["identical"] and s["csv"]["header_same"] and s["csv"]["duplicate_updates_b"] == 0
        and s["history"]["identical"] for s in res["stages"].values())
    res["identical"] = bool(ok)
    return res


def _np(x):
    import numpy as np

    return np.asarray(x)


# --------------------------------------------------------------------------------------------


def parse_kill_points(items: list[str]) -> list[tuple]:
    """``["critic:2", "critic:4:write"]`` -> ``[("critic", 2), ("critic", 4, "write")]``."""
    pts = []
    for it in items:
        parts = it.split(":")
        ok = len(parts) in (2, 3) and parts[0] in ("critic", "rbf") and parts[1].isdigit() and int(parts[1]) >= 1
        if not ok or (len(parts) == 3 and parts[2] != "write"):
            raise SystemExit(f"--kill-at: expected STAGE:STEP or STAGE:STEP:write with STAGE critic or rbf (got {it!r})")
        pts.append((parts[0], int(parts[1]), *parts[2:]))
    return pts


def kill_resume(config: str | Path, work: str | Path, kill_points: list[tuple], delay: float = 0.0,
                parallel: bool = False, timeout: float = 900.0) -> dict:
    """The whole procedure (module docstring); returns the figures (``ok`` says whether all matched)."""
    import yaml

    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    a, b = work / "A", work / "B"
    for d in (a, b):
        if d.exists():
            shutil.rmtree(d)
    mode = (yaml.safe_load(Path(config).read_text()).get("train") or {}).get("mode", "both")
    stages = ("critic",) if mode == "critic" else ("critic", "rbf")
    t_all = time.perf_counter()
    res: dict = {"config": str(config), "kill_points": [":".join(map(str, k)) for k in kill_points], "parallel": parallel}
    proc_a = None
    if parallel:
        t_a = time.perf_counter()
        fa = open(work / "A.log", "w")
        proc_a = subprocess.Popen(train_cmd(config, a), stdout=fa, stderr=subprocess.STDOUT, env=_env(), cwd=ROOT)
    else:
        res["uninterrupted"] = run_to_end(train_cmd(config, a), work / "A.log", timeout)
    kills, resumes = [], []
    try:
        for i, (stage, step, *mode) in enumerate(kill_points):
            kills.append(run_and_kill(train_cmd(config, b, resume=i > 0), b, stage, step, stages, work / f"B{i}.log", delay, timeout,
                                      during_write=mode == ["write"]))
        resumes.append(run_to_end(train_cmd(config, b, resume=True), work / f"B{len(kill_points)}.log", timeout))
    finally:
        if proc_a is not None:
            rc = proc_a.wait(timeout=timeout)
            fa.close()
            res["uninterrupted"] = {"rc": rc, "wall_s": round(time.perf_counter() - t_a, 2)}
    res["kills"] = kills
    res["resume_final"] = resumes[-1]
    ok = res["uninterrupted"]["rc"] == 0 and resumes[-1]["rc"] == 0 and all(k["sigkill"] for k in kills)
    if ok:
        res["compare"] = compare_runs(a, b)
        ok = res["compare"]["identical"]
    res["ok"] = bool(ok)
    res["wall_s"] = round(time.perf_counter() - t_all, 2)
    return res


def summary_line(res: dict) -> dict:
    """The one-line figures of a :func:`kill_resume` result."""
    c = res.get("compare", {})
    st = c.get("stages", {})
    return {
        "ok": res["ok"],
        "kills": [{"stage": k["stage"], "at_checkpoint": k["after_checkpoint"],
                   "when": ("during its write" if not k["missed_write"] else "after its write (write window missed)") if k["during_write"] else "after it",
                   "rc": k["rc"],
                   "killed_by_signal": k["killed_by_signal"],
                   "checkpoints_left": {s: v["checkpoints"] for s, v in k["left_behind"].items()},
                   "partial_left": sum(len(v["partial"]) for v in k["left_behind"].values())} for k in res["kills"]],
        "params_max_abs_diff": c.get("final_params", {}).get("max_abs_diff"),
        "params_bit_identical": c.get("final_params", {}).get("bit_identical"),
        "state_max_abs_diff": max((s["state_max_abs_diff"] for s in st.values()), default=None),
        "curves_identical": all(s["csv"]["identical"] and s["history"]["identical"] for s in st.values()) if st else None,
        "curves_max_abs_diff": max((max(s["csv"]["max_abs_diff"], s["history"]["max_abs_diff"]) for s in st.values()), default=None),
        "curve_rows": {k: s["csv"]["rows_b"] for k, s in st.items()},
        "wall_uninterrupted_s": res["uninterrupted"]["wall_s"],
        "wall_killed_s": [k["wall_s"] for k in res["kills"]],
        "wall_resume_final_s": res["resume_final"]["wall_s"],
        "wall_s": res["wall_s"],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "train_tiny.yaml"))
    ap.add_argument("--kill-at", nargs="+", default=["critic:2", "critic:4:write", "rbf:2"], metavar="STAGE:STEP[:write]",
                    help="kill once this checkpoint has appeared (:write = while it is being written); "
                         "several points = kill, resume, kill again, ...")
    ap.add_argument("--delay", type=float, default=0.0, help="seconds between seeing the checkpoint and SIGKILL")
    ap.add_argument("--parallel", action="store_true", help="run the uninterrupted run A at the same time as B")
    ap.add_argument("--work", default=None, help="folder for A, B and the logs (default: a temporary folder)")
    ap.add_argument("--keep-work", action="store_true")
    ap.add_argument("--timeout", type=float, default=900.0)
    args = ap.parse_args(argv)
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="kill_resume_"))
    try:
        res = kill_resume(args.config, work, parse_kill_points(args.kill_at), args.delay, args.parallel, args.timeout)
        print(json.dumps(res, indent=1, default=str))
        print(json.dumps(summary_line(res), default=str))
    finally:
        if not args.keep_work and not args.work:
            shutil.rmtree(work, ignore_errors=True)
    return 0 if res["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
