"""Paper B's bound: eq. B17 (the 0.01646 of Section IV), Lemma 1 as printed, the numerical C_f
against independent finite-difference lower bounds and the vertex maximum, Lemmas 2 and 4,
Assumptions 3-4, and the `covg iss-bound` entry point."""
import argparse
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from covg_jax.config import ConfigError
from covg_jax.nmpc import cli, iss
from covg_jax.nmpc.config import load_paper_b, replace
from covg_jax.nmpc.model import euler_step


def test_eq_b17_gives_the_papers_bound():
    xi = iss.eq_b17(alpha_eps=0.01, alpha_eps_f=0.0, C_E=0.2, C_f=1.13137085, N=10)
    assert round(xi, 5) == 0.01646
    # 0.8 sqrt(2) is the C_f behind the printed bound; the printed 1.11313708 gives another number
    assert abs(iss.eq_b17(0.01, 0.0, 0.2, 0.8 * math.sqrt(2), 10) - xi) < 1e-9
    assert round(iss.eq_b17(0.01, 0.0, 0.2, 1.11313708, 10), 5) == 0.01906
    assert iss.implied_cf(xi, 0.01, 0.0, 0.2, 10) == pytest.approx(1.13137085, rel=1e-12)


def test_assumptions_and_lemma4_for_the_paper_numbers():
    assert iss.assumption3_CE(0.1, 1.0) == pytest.approx(0.2)
    assert iss.assumption4_alpha(0.1, 1.0) == pytest.approx(0.01)
    assert iss.lemma4_CF(4, 0.5, 0.38, 5.0) == pytest.approx(2 * math.sqrt(4 * (0.25 + 0.1444)) * 5)
    m = iss.lemma2_margins(1.1, 0.01, 4)
    np.testing.assert_allclose(m, [0.01, 0.021, 0.0331])


def test_lemma1_as_printed_is_five_sqrt2():
    """Every term but the 1 is small with the paper's numbers, so the printed formula gives 5 sqrt(2)."""
    for case in ("constant", "known"):
        r = iss.lemma1_cf(0.04, 1.0, 0.5, (0.2,) * 3, (0.2,) * 3, 0.5, 0.38, case)
        assert r["max"] == 1.0
        assert r["cf"] == pytest.approx(5 * math.sqrt(2))
        assert max(v for k, v in r["terms"].items() if k != "1") < 0.02
    with pytest.raises(ValueError, match="case"):
        iss.lemma1_cf(0.04, 1.0, 0.5, (0.2,) * 3, (0.2,) * 3, 0.5, 0.38, "estimated")


def _fd_norm(s, V, z, dt=0.04, lam=1.0, h=1e-6):
    """Spectral norm of a central finite-difference Jacobian of eq. B6 (numpy, independent of jax AD)."""
    J = np.zeros((8, 8))
    for i in range(8):
        e = np.zeros(8)
        e[i] = h
        J[:, i] = (np.asarray(euler_step(jnp.asarray(s + e), V, z, dt, lam))
                   - np.asarray(euler_step(jnp.asarray(s - e), V, z, dt, lam))) / (2 * h)
    return np.linalg.norm(J, 2)


@pytest.mark.parametrize("case", ["constant", "known"])
def test_numerical_cf_bounds(case):
    cfg = load_paper_b()
    est = iss.numerical_cf(cfg, case, key=jax.random.PRNGKey(11), samples=3000, starts=8, ascent_steps=60)
    # an independent sample with finite differences is a lower bound
    rng = np.random.default_rng(0)
    lo = 0.0
    for _ in range(40):
        s = rng.uniform(np.tile([-0.5, -0.38], 4), np.tile([0.5, 0.38], 4))
        V = rng.choice([-0.2, 0.2], 6)
        z = np.full(4, 0.5) if case == "constant" else rng.uniform(0.3, 1.2, 4)
        lo = max(lo, _fd_norm(s, jnp.asarray(V), jnp.asarray(z)))
    assert est["cf"] >= lo - 1e-8
    assert est["cf"] >= est["sample_max"]
    # the AD norm agrees with finite differences at the maximiser
    a = est["argmax"]
    fd = _fd_norm(np.asarray(a["s"]), jnp.asarray(a["V"]), jnp.asarray(a["z"]))
    assert fd == pytest.approx(est["cf"], rel=1e-7)
    # the norm is convex blockwise, so the exact maximum is at a vertex; the ascent reaches it
    if case == "constant":
        vmax = iss.vertex_cf(cfg, case)
        assert est["cf"] <= vmax + 1e-10
        assert est["cf"] == pytest.approx(vmax, rel=1e-6)
        assert 1.0 < vmax < 1.05  # far below the printed 1.113 and the formula's 7.07


def test_bound_report_and_cli(capsys):
    cfg = replace(load_paper_b(), **{"bound.cf_samples": 500, "bound.cf_ascent_starts": 2, "bound.cf_ascent_steps": 10})
    rep = iss.bound_report(cfg, numerical=True, vertex=False)
    assert rep["C_E"] == pytest.approx(0.2) and rep["alpha_eps"] == pytest.approx(0.01)
    c = rep["cases"]["constant"]
    assert round(c["xi_bound"]["implied"], 5) == 0.01646
    assert c["xi_bound"]["formula"] < 1e-8
    lo, hi = rep["cf_implied_range"]
    assert lo <= 0.8 * math.sqrt(2) <= hi
    text = iss.format_report(rep)
    assert "0.01646" in text and "7.07106781" in text and "1.11313708" in text

    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="cmd", required=True)
    cli.register(sub)
    args = p.parse_args(["iss-bound", "--json"])
    assert args.func(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert round(out["cases"]["known"]["xi_bound"]["implied"], 5) == 0.01646
    assert out["cases"]["known"]["vertex_cf"] >= out["cases"]["known"]["numerical"]["cf"] - 1e-10
    args = p.parse_args(["iss-bound", "/nonexistent.yaml"])
    with pytest.raises(ConfigError, match="no such file"):
        args.func(args)
    # --set: an unknown key, a non-number and an out-of-range value are refused with the key
    for kv, match in (("bound.cf_samplez=64", "bound.cf_samplez"), ("bound.cf_samples=abc", "bound.cf_samples"),
                      ("bound.cf_samples=3", "bound.cf_samples")):
        args = p.parse_args(["iss-bound", "--set", kv])
        with pytest.raises(ConfigError, match=match):
            args.func(args)
