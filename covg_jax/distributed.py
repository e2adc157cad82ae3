"""Sweeps across processes and hosts on JAX's own distributed runtime (docs/scaling.md).

    s = settings_from(args_or_None)     # --coordinator/--num-processes/--process-id, or COVG_* env
    initialize(s)                       # jax.distributed (gloo collectives on CPU), a heartbeat thread
    x = to_global(host_array, sharding) # the same host data on every process -> one global array
    t = replicate(tree, mesh)           # a pytree of host data -> global arrays replicated on the mesh
    y = to_host(global_array)           # gathered to every process (a collective)

Sweeps: every process builds the same scenes from the seed; a chunk is one global array over the
mesh of every process's devices; metrics are gathered to every process and process 0 alone writes.
Training (``covg_jax.learn.train``): the learner state is replicated, each device rolls out its
share of the windows and the gradients are reduced over the mesh inside the jitted update. A
process that dies makes the next collective fail at once (gloo: connection reset); the survivors
then name the lost process from the heartbeat counters each process keeps in the coordination
service's key-value store, print one line and exit with status 3 (:class:`LostProcess`). A process
whose counter stands still for ``timeout_s`` (stopped, or hung without dying: no collective
fails) makes the others stop the same way from their heartbeat thread (:func:`on_lost` lets a
training run save first). A process that never joins makes ``initialize`` fail after
``timeout_s``. The coordination service runs in a process of its own
(:class:`ServiceProcess`), so losing process 0 does not abort the others.
"""

from __future__ import annotations

import atexit
import dataclasses
import functools
import os
import threading
import time

import numpy as np

ENV = {"coordinator": "COVG_COORDINATOR", "num_processes": "COVG_NUM_PROCESSES", "process_id": "COVG_PROCESS_ID",
       "timeout_s": "COVG_DISTRIBUTED_TIMEOUT"}
DEFAULT_TIMEOUT_S = 180
BEAT_S = 0.5  # heartbeat period of the liveness counters
SHUTDOWN_GRACE_S = 2.0  # the service outlives the shutdown barrier by this long (ServiceProcess)


class DistributedError(RuntimeError):
    """Joining or running across processes failed; the message is one line."""


class LostProcess(DistributedError):
    """A process of the run stopped (``missing``: their ids; ``head``: the message without what
    this process does about it, so an outer layer can state its own outcome, :func:`restate`)."""

    def __init__(self, msg: str, missing: tuple[int, ...], head: str | None = None):
        super().__init__(msg)
        self.missing = missing
        self.head = head or msg


@dataclasses.dataclass(frozen=True)
class Settings:
    coordinator: str | None = None  # HOST:PORT of process 0
    num_processes: int = 1
    process_id: int = 0
    timeout_s: int = DEFAULT_TIMEOUT_S

    @property
    def enabled(self) -> bool:
        return self.num_processes > 1


def settings_from(coordinator=None, num_processes=None, process_id=None, timeout_s=None, environ=None) -> Settings:
    """Settings from explicit values, else the ``COVG_*`` environment variables (a cluster
    launcher sets those; under SLURM, ``SLURM_NTASKS`` / ``SLURM_PROCID`` fill the count and the
    id). Checked: a count >= 1, an id in [0, count), a coordinator for more than one process."""
    env = os.environ if environ is None else environ

    def pick(value, key, conv, slurm=None):
        if value is not None:
            return conv(value), f"--{key.replace('_', '-')}"
        if ENV[key] in env:
            return conv(env[ENV[key]]), ENV[key]
        if slurm and slurm in env:
            return conv(env[slurm]), slurm
        return None, key

    try:
        coord, _ = pick(coordinator, "coordinator", str)
        n, n_src = pick(num_processes, "num_processes", int, "SLURM_NTASKS")
        pid, pid_src = pick(process_id, "process_id", int, "SLURM_PROCID")
        t, t_src = pick(timeout_s, "timeout_s", int)
    except ValueError as e:
        raise DistributedError(f"distributed settings: {e}") from None
    n = 1 if n is None else n
    pid = 0 if pid is None else pid
    t = DEFAULT_TIMEOUT_S if t is None else t
    if n < 1:
        raise DistributedError(f"{n_src}: {n} processes; need at least 1")
    if not 0 <= pid < n:
        raise DistributedError(f"{pid_src}: process id {pid} outside [0, {n})")
    if t < 1:
        raise DistributedError(f"{t_src}: timeout {t} s; need at least 1")
    if n > 1 and not coord:
        raise DistributedError(f"{n} processes need a coordinator: --coordinator HOST:PORT (or {ENV['coordinator']})")
    return Settings(coord, n, pid, t)


_STATE: dict = {}


def add_arguments(parser) -> None:
    """The ``--coordinator / --num-processes / --process-id / --distributed-timeout`` flags."""
    g = parser.add_argument_group("across processes (docs/scaling.md; the same from COVG_COORDINATOR, COVG_NUM_PROCESSES, "
                                  "COVG_PROCESS_ID, COVG_DISTRIBUTED_TIMEOUT)")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT", help="address of process 0 (jax.distributed)")
    g.add_argument("--num-processes", type=int, default=None, metavar="N", help="processes in the run (default 1)")
    g.add_argument("--process-id", type=int, default=None, metavar="I", help="this process's id in [0, N)")
    g.add_argument("--distributed-timeout", type=int, default=None, metavar="S",
                   help="seconds to wait for every process to join, and for a silent one before stopping (default 180)")


def join(args) -> None:
    """Join a multi-process run when the flags of :func:`add_arguments` (or the ``COVG_*``
    environment) ask for one; call it before anything touches the XLA backend."""
    initialize(settings_from(args.coordinator, args.num_processes, args.process_id, args.distributed_timeout))


def enabled() -> bool:
    """Whether this process is part of a multi-process run."""
    s = _STATE.get("settings")
    return s is not None and s.enabled


def initialize(s: Settings) -> None:
    """Join the run (no-op for one process): gloo CPU collectives, ``jax.distributed.initialize``
    with ``s.timeout_s`` for joining and for JAX's heartbeats, then a daemon thread that advances
    this process's liveness counter."""
    if not s.enabled or _STATE.get("settings") == s:
        return
    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    others = [i for i in range(s.num_processes) if i != s.process_id]
    msg = (f"process {s.process_id} of {s.num_processes}: could not join the run at {s.coordinator} within {s.timeout_s} s "
           f"(process{'es' if len(others) > 1 else ''} {', '.join(map(str, others))} did not join, or the coordinator is unreachable)")

    def give_up():  # JAX's own join timeout aborts the process (SIGABRT, a stack trace): stop first, in one line
        import sys

        print(f"error: {msg}", file=sys.stderr, flush=True)
        os._exit(3)

    timer = threading.Timer(s.timeout_s, give_up)
    timer.daemon = True
    timer.start()
    from jax._src import distributed as jd

    lib = getattr(jd, "_jax", None)  # private: a JAX release without it keeps its in-process service
    make_service = getattr(lib, "get_distributed_runtime_service", None)
    if make_service is not None:
        lib.get_distributed_runtime_service = functools.partial(ServiceProcess, timeout_s=s.timeout_s)  # process 0 only
    try:
        jax.distributed.initialize(coordinator_address=s.coordinator, num_processes=s.num_processes, process_id=s.process_id,
                                   initialization_timeout=s.timeout_s + 60, heartbeat_timeout_seconds=s.timeout_s)
    except Exception as e:  # noqa: BLE001 - every way joining fails
        first = (str(e).strip().splitlines() or [type(e).__name__])[0][:160]
        raise DistributedError(f"{msg}: {first}") from None
    finally:
        if make_service is not None:
            lib.get_distributed_runtime_service = make_service
        timer.cancel()
    _STATE["settings"] = s
    _STATE["client"] = client = _client()
    stop = threading.Event()

    def beat():
        # advance this process's counter; watch the others': one that stands still for
        # ``timeout_s`` is a process that hangs (stopped, or wedged without dying), which no
        # collective reports (the others would wait in it): stop with one line naming it
        k = 0
        others = [i for i in range(s.num_processes) if i != s.process_id]
        seen = {i: (None, time.monotonic()) for i in others}
        while not stop.is_set():
            k += 1
            try:
                client.key_value_set(f"covg/beat/{s.process_id}", str(k), allow_overwrite=True)
                now = time.monotonic()
                beats = _beats(client)
                for i in others:
                    v = beats.get(i)
                    if v != seen[i][0]:
                        seen[i] = (v, now)
            except Exception:  # noqa: BLE001 - the coordinator is gone: the next collective reports it
                return
            silent = tuple(i for i in others if now - seen[i][1] > s.timeout_s)
            if silent:
                _stop_for_silence(s, silent)
                return
            stop.wait(BEAT_S)

    thread = threading.Thread(target=beat, name="covg-heartbeat", daemon=True)
    thread.start()
    atexit.register(_stop_heartbeat, stop, thread)  # after jax's own exit handler was registered, so it runs first


def _stop_heartbeat(stop: threading.Event, thread: threading.Thread, wait_s: float = 2 * BEAT_S + 5.0) -> None:
    """Stop the heartbeat thread and wait for it, at the interpreter's exit: a daemon thread
    still inside a key-value call when the interpreter finalizes is ended by ``pthread_exit``,
    whose unwinding through the C++ binding aborts the process (``FATAL: exception not
    rethrown``, SIGABRT), after a run that had succeeded. Registered after JAX's exit handler
    (which shuts the client down), it runs before it."""
    stop.set()
    thread.join(wait_s)


class ServiceProcess:
    """JAX's coordination service in a process of its own, started by process 0 in place of the
    in-process one ``jax.distributed.initialize`` would start (same arguments).

    Why: every process's JAX client polls the service and, when it cannot reach it, aborts the
    process at once (SIGABRT and a stack trace; the callback that would change that cannot be
    set from Python). Hosted inside process 0, the service dies with it and takes every survivor
    down before it can say what happened or save anything. Out of process, and ``recoverable``
    (a stopped process is not broadcast as a fatal error), it outlives process 0: the survivors
    see the failed collective, name the lost process and save (:func:`lost`). ``shutdown`` (JAX
    calls it at exit, after the clients' shutdown barrier) stops it ``SHUTDOWN_GRACE_S`` later (the
    other processes' barrier replies still in flight; stopped under them, those processes abort);
    when process 0 dies, the service serves the survivors ``timeout_s`` longer, then stops by itself."""

    def __init__(self, address: str, num_nodes: int, heartbeat_timeout=None, shutdown_timeout=None, recoverable=None,
                 timeout_s: int = DEFAULT_TIMEOUT_S, **_):
        import subprocess
        import sys

        code = "import sys; from covg_jax.distributed import serve; serve(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))"
        self.proc = subprocess.Popen([sys.executable, "-c", code, address, str(num_nodes), str(int(heartbeat_timeout or timeout_s))],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                                     start_new_session=True)
        line = self.proc.stdout.readline().strip()
        if line != "ready":
            self.proc.kill()
            raise DistributedError(f"the coordination service at {address} did not start ({line or 'no output'}; is the port in use?)")

    def shutdown(self) -> None:
        try:
            self.proc.stdin.write("stop\n")
            self.proc.stdin.flush()
            self.proc.wait(timeout=30)
        except Exception:  # noqa: BLE001 - already gone
            self.proc.kill()


def serve(address: str, num_nodes: int, timeout_s: int) -> None:
    """The body of :class:`ServiceProcess`: a recoverable coordination service at ``address``;
    stops on ``stop`` from process 0, or ``timeout_s`` after process 0 is gone (end of input)."""
    import sys

    from jax._src.lib import _jax

    try:
        service = _jax.get_distributed_runtime_service(address, num_nodes, heartbeat_timeout=timeout_s, recoverable=True)
    except Exception as e:  # noqa: BLE001
        print((str(e).strip().splitlines() or [type(e).__name__])[0][:200], flush=True)
        return
    print("ready", flush=True)
    line = sys.stdin.readline()
    if line.strip() != "stop":  # process 0 died: the survivors still name the lost process and save
        time.sleep(timeout_s)
    else:  # process 0 passed the shutdown barrier; the others' replies may still be on their way,
        time.sleep(SHUTDOWN_GRACE_S)  # and a service stopped under them aborts those processes
    service.shutdown()
    os._exit(0)


def _beats(client) -> dict[int, str]:
    """Every process's liveness counter, by process id (one key-value request)."""
    return {int(k.rsplit("/", 1)[1]): v for k, v in client.key_value_dir_get("covg/beat/")}


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` now: the coordinator address of processes on one machine
    (tests, benchmarks, a workstation)."""
    import socket

    with socket.socket() as sock:
        sock.bind((host, 0))
        return sock.getsockname()[1]


def on_lost(hook) -> None:
    """Register ``hook(missing)`` (or ``None`` to clear it): what a process must save when it
    stops because another one fell silent (called from the heartbeat thread, then exit 3)."""
    _STATE["on_lost"] = hook


def _stop_for_silence(s: Settings, silent: tuple[int, ...]) -> None:
    import sys

    note = ""
    hook = _STATE.get("on_lost")
    if hook is not None:
        try:
            note = hook(silent) or ""
        except Exception as e:  # noqa: BLE001 - the stop must happen anyway
            note = f"; could not save ({type(e).__name__}: {str(e)[:120]})"
    who = ", ".join(map(str, silent))
    print(f"\nerror: process {s.process_id} of {s.num_processes}: lost process {who} (silent for {s.timeout_s} s: "
          f"stopped or hung){note}", file=sys.stderr, flush=True)
    os._exit(3)


def _client():
    from jax._src import distributed as jd

    return jd.global_state.client


def process_count() -> int:
    import jax

    return jax.process_count()


def is_writer() -> bool:
    """Whether this process writes outputs (process 0)."""
    import jax

    return jax.process_index() == 0


def check_shared_folder(path, flag: str = "--out") -> None:
    """Every process sees the same folder at ``path`` (no-op for one process), or every process
    stops with the same one-line :class:`DistributedError` naming the processes that do not.

    A training run reads and writes its checkpoints through ``--out`` on every process (orbax's
    multi-process saves; each process's resume decision): on a folder that is not shared (a
    host-local disk, a relative path from different working directories) the processes would
    decide differently and wait on each other in the next collective. Process 0 writes a token
    into ``path``; the others read it; process 0 gathers their answers and says the verdict
    through the coordination service's key-value store."""
    from pathlib import Path

    if not enabled():
        return
    s, client = _STATE["settings"], _STATE["client"]
    path = Path(path)
    marker = path / ".covg-shared-folder"
    n = _STATE["shared_checks"] = _STATE.get("shared_checks", 0) + 1
    key = f"covg/shared/{n}"
    wait_ms = int(s.timeout_s * 1000)
    try:
        if s.process_id == 0:
            problem = _write_and_gather(client, key, marker, s.num_processes, wait_ms, flag)
            if problem:
                problem = f"{flag} {path}: {problem}"
            client.key_value_set(f"{key}/verdict", problem or "ok")
        else:
            token = client.blocking_key_value_get(f"{key}/token", wait_ms)
            if token:  # empty: process 0 could not write it, the verdict says why
                try:
                    seen = marker.read_text()
                except OSError:
                    seen = None
                client.key_value_set(f"{key}/{s.process_id}", "ok" if seen == token else str(path.resolve()))
            problem = client.blocking_key_value_get(f"{key}/verdict", wait_ms)
            problem = "" if problem == "ok" else problem
    except Exception as e:  # noqa: BLE001 - a peer stopped while checking
        raise lost(e) from None
    if problem:
        raise DistributedError(f"process {s.process_id} of {s.num_processes}: {problem}")


def _write_and_gather(client, key: str, marker, num_processes: int, wait_ms: int, flag: str) -> str:
    """Process 0's part of :func:`check_shared_folder`: write the token, publish it, gather the
    others' answers; what is wrong, or ``""``."""
    import uuid

    token = uuid.uuid4().hex
    try:
        marker.parent.mkdir(parents=True, exist_ok=True)
        marker.write_text(token)
    except OSError as e:
        client.key_value_set(f"{key}/token", "")
        return f"process 0 cannot write there ({type(e).__name__}: {e})"
    client.key_value_set(f"{key}/token", token)
    answers = {i: client.blocking_key_value_get(f"{key}/{i}", wait_ms) for i in range(1, num_processes)}
    marker.unlink(missing_ok=True)
    blind = [i for i, a in answers.items() if a != "ok"]
    if not blind:
        return ""
    many = len(blind) > 1
    return (f"not the same folder on every process (process{'es' if many else ''} {', '.join(map(str, blind))} "
            f"do{'' if many else 'es'} not see the token process 0 wrote there, looking in {answers[blind[0]]}): "
            f"a run across hosts needs {flag} on a filesystem every host sees, as an absolute path")


def missing_processes(wait_s: float = 3 * BEAT_S + 1.0) -> tuple[int, ...]:
    """Processes whose liveness counter does not advance within ``wait_s`` (all others when the
    coordination service itself is gone: then process 0, which hosts it, is named)."""
    s = _STATE.get("settings")
    client = _STATE.get("client")
    if s is None or client is None:
        return ()
    others = [i for i in range(s.num_processes) if i != s.process_id]

    def read():
        beats = _beats(client)
        return {i: beats.get(i) for i in others}

    try:
        a = read()
        time.sleep(wait_s)
        b = read()
    except Exception:  # noqa: BLE001 - no coordination service: its host, process 0, is gone
        return (0,) if s.process_id != 0 else tuple(others)
    return tuple(i for i in others if a[i] == b[i])


def lost(exc: BaseException, outcome: str = "stopping, no outputs written") -> LostProcess:
    """The one-line error for a failed collective: which process stopped, the cause, and what this
    process does about it (``outcome``)."""
    s = _STATE.get("settings") or Settings()
    gone = missing_processes()
    first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:160]
    who = ", ".join(str(i) for i in gone) if gone else "unknown"
    head = f"process {s.process_id} of {s.num_processes}: lost process {who} ({first})"
    return LostProcess(f"{head}; {outcome}", gone, head)


def restate(exc: BaseException, outcome: str) -> LostProcess:
    """The lost-peer error of ``exc`` with this layer's ``outcome``: a training run that lost a peer
    inside a sweep it called says what it checkpointed, not the sweep's "no outputs written"."""
    if isinstance(exc, LostProcess):
        return LostProcess(f"{exc.head}; {outcome}", exc.missing, exc.head)
    return lost(exc, outcome)


def writer_after_loss(missing: tuple[int, ...]) -> bool:
    """Whether this process writes what must be saved after losing ``missing``: the lowest
    surviving id (process 0 while the survivors cannot tell who stopped)."""
    s = _STATE.get("settings") or Settings()
    alive = [i for i in range(s.num_processes) if i not in missing]
    return bool(alive) and s.process_id == alive[0]


def to_global(x, sharding):
    """``x`` (host data, the same on every process) as a global array of ``sharding``; unchanged
    when the sharding is addressable from this process alone."""
    import jax

    if sharding is None or sharding.is_fully_addressable or isinstance(x, jax.Array) and not x.is_fully_addressable:
        return x
    a = np.asarray(x)
    return jax.make_array_from_callback(a.shape, sharding, lambda idx: a[idx])


def replicate(tree, mesh):
    """Every leaf of ``tree`` (host data, the same on every process) as an array replicated over
    ``mesh`` (a global array across processes). Also on one process: a jitted function whose
    outputs come back with this sharding is then called with the same input shardings each time
    (another sharding would compile it again)."""
    import jax

    repl = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    if repl.is_fully_addressable:
        return jax.device_put(tree, repl)
    return jax.tree_util.tree_map(lambda a: to_global(a, repl), tree)


def to_host(x) -> np.ndarray:
    """A (possibly global) array as one numpy array on every process (a collective when global)."""
    import jax

    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        from jax.experimental import multihost_utils

        try:
            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        except Exception as e:  # noqa: BLE001 - a peer died: name it
            raise lost(e) from None
    return np.asarray(x)
