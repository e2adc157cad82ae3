"""`covg reproduce paper-a`: its statistics and a smoke run of each part on tiny settings."""

import json
import math

import numpy as np
import pytest

from covg_jax.studies import reproduce
from covg_jax.config import resolve_config


def test_wilson_interval_known_values():
    lo, hi = reproduce.wilson(0, 100)
    assert lo == 0.0 and hi == pytest.approx(0.0370, abs=1e-4)  # the "rule of 3.7" for 0/100
    lo, hi = reproduce.wilson(50, 100)
    assert lo == pytest.approx(0.4038, abs=1e-4) and hi == pytest.approx(0.5962, abs=1e-4)
    assert all(math.isnan(v) for v in reproduce.wilson(0, 0))


def test_bootstrap_median_brackets_the_median():
    x = np.random.default_rng(0).normal(10.0, 2.0, 400)
    med, lo, hi = reproduce.bootstrap_median(x)
    assert lo < med < hi and med == pytest.approx(np.median(x))
    assert hi - lo < 1.0  # ~ 2 * 1.96 * 1.25 sigma / sqrt(n)


def test_normalised_error_is_the_norm_over_focal_lengths():
    cfg = resolve_config("paper_sim")
    s_star = np.zeros(8)
    s = np.tile([cfg.camera.fx, cfg.camera.fy], 4) * 0.1
    assert reproduce.normalised_error(cfg, s, s_star) == pytest.approx(0.1 * math.sqrt(8))


def test_simulation_and_randomized_smoke(tmp_path):
    sim_res = reproduce.simulation(tmp_path, steps=20, methods=("ibvs", "ppc_ibvs"))
    assert set(sim_res["table"]) == {"ibvs", "ppc_ibvs"}
    assert (tmp_path / "fig3a_trajectories.png").stat().st_size > 0
    assert (tmp_path / "fig3b_error.png").stat().st_size > 0
    assert "| IBVS (Z*) |" in (tmp_path / "table_simulation.md").read_text()
    rnd = reproduce.randomized(tmp_path, scenes=4, steps=10, methods=("ibvs",), progress=False)
    r = rnd["table"]["ibvs"]
    assert r["scenes"] <= 4 and 0.0 <= r["collision"]["rate"] <= 1.0
    lo, hi = r["collision"]["ci95"]
    assert lo <= r["collision"]["rate"] <= hi
    assert json.loads((tmp_path / "table_random.json").read_text())["_config"]["dt"] == 0.1


@pytest.mark.slow
def test_hardware_smoke(tmp_path):
    res = reproduce.hardware(tmp_path, reps=2, steps=10)
    assert res["table"]["repetitions"] == 2
    assert (tmp_path / "table_hardware.md").exists()


def test_paper_a_runs_the_committed_bundle_where_it_matches_and_the_defaults_elsewhere():
    """As ``covg sweep`` does: the committed bundle for a config it was trained for (the 20 Hz
    simulation part's CoVG-MPC), the untrained defaults for the 10 Hz randomized comparison, the
    baselines, and everything with ``trained=False`` (``--untrained``)."""
    import jax.numpy as jnp

    from covg_jax import bundle
    from covg_jax.config import replace
    from covg_jax.control import controllers

    sim_cfg = controllers.configure(resolve_config("paper_sim"), "covg_mpc")
    if bundle.default_params(sim_cfg, jnp.float32) is None:
        pytest.skip("no committed bundle matches paper_sim")
    assert "trained bundle" in reproduce.method_params(sim_cfg, jnp.float32, True)[1]
    assert reproduce.method_params(sim_cfg, jnp.float32, False)[1] == "untrained defaults"
    rnd = replace(sim_cfg, **reproduce.RANDOM_OVERRIDES)
    assert reproduce.method_params(rnd, jnp.float32, True)[1] == "untrained defaults"
    ibvs = controllers.configure(resolve_config("paper_sim"), "ibvs")
    assert reproduce.method_params(ibvs, jnp.float32, True)[1] == "untrained defaults"
