"""The package's layers as a checked contract (docs/architecture.md, pyproject.toml
``[tool.importlinter]``): the contract holds, an upward import breaks it, there is no import cycle,
and the flat module paths of before the layout still import."""

import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _lint(cwd: Path, env=None) -> subprocess.CompletedProcess:
    code = "import sys; from importlinter.cli import lint_imports; sys.exit(lint_imports(no_cache=True, no_logo=True))"
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True, timeout=300)


def test_the_layer_contract_holds():
    r = _lint(ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "1 kept, 0 broken" in r.stdout


def test_an_upward_import_breaks_the_contract(tmp_path):
    """A copy of the package with one function-level import from the model layer into the sim
    layer (the kind of import a cycle starts with) fails the same contract, naming the import."""
    shutil.copytree(ROOT / "covg_jax", tmp_path / "covg_jax", ignore=shutil.ignore_patterns("__pycache__", "configs"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    cam = tmp_path / "covg_jax" / "model" / "camera.py"
    cam.write_text(cam.read_text() + "\n\ndef _upward():\n    from covg_jax.sim import sweep  # deliberate upward import\n\n    return sweep\n")
    env = dict(os.environ, PYTHONPATH=str(tmp_path))
    r = _lint(tmp_path, env)
    assert r.returncode != 0, r.stdout
    assert "BROKEN" in r.stdout and "covg_jax.model.camera -> covg_jax.sim.sweep" in r.stdout, r.stdout


def _strongly_connected(graph: dict) -> list[set]:
    """Tarjan's strongly connected components of ``{node: set(successors)}``."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]
    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10000))

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on.discard(w)
                comp.add(w)
                if w == v:
                    break
            out.append(comp)

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_no_import_cycle_in_the_package():
    grimp = pytest.importorskip("grimp")
    g = grimp.build_graph("covg_jax", cache_dir=None)
    graph = {m: set(g.find_modules_directly_imported_by(m)) for m in g.modules}
    cycles = [c for c in _strongly_connected(graph) if len(c) > 1]
    assert not cycles, cycles
    # the Tarjan above against a known cycle
    assert [c for c in _strongly_connected({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) if len(c) > 1] == [{"a", "b", "c"}]


def test_old_flat_paths_import_the_moved_modules():
    from covg_jax.learn import train
    from covg_jax.model import camera

    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        import covg_jax.train as old_train
        from covg_jax import camera as old_camera
        from covg_jax import sim

        rollout = sim.rollout
    assert old_train is train and old_camera is camera
    from covg_jax.sim import episode

    assert rollout is episode.rollout
    assert any("moved to covg_jax.learn.train" in str(x.message) for x in w)
    assert all(issubclass(x.category, DeprecationWarning) for x in w if "moved" in str(x.message))
    from covg_jax.export import OnlineController  # the public deployment API, unchanged
    from covg_jax.deploy.online import OnlineController as OC

    assert OnlineController is OC


def test_the_committed_layer_graph_is_the_generated_one():
    pytest.importorskip("grimp")
    sys.path.insert(0, str(ROOT / "experiments"))
    try:
        import architecture_graph as ag
    finally:
        sys.path.pop(0)
    block, _ = ag.mermaid()
    assert ag.committed_block(ag.DOC.read_text()) == block, "run: python experiments/architecture_graph.py --write"
