"""An evolution strategy on the closed-loop task (issue 28, docs/training.md "The evolution
strategy"): the context map (control/context.py, D10) and the critic's scales trained on what a
user judges, whole episodes of the simulator's own loop (``sim.run_batch``: the sweeps' step, the
faults path and the termination rules), over fresh randomized scenes every generation, with the
faults of ``covg robustness`` randomized by the training families (domain randomization).

    theta  = [context bias (5), critic log-scales (2)]            (``what: constant``: kappa fixed)
           + [context weights (Nc x 5)]                           (``what: context``: the learned map)
           + [context affine part A (8 x 5)]                      (``what: affine``: the map's linear
                                                                   part alone, D11, RBF weights 0;
                                                                   the bias entries then the logits
                                                                   at c = 1)
    (``schedules`` / ``features`` restrict theta to some columns / rows; the rest stays neutral;
     ``fixed_ends`` holds the ``ends`` entries of some features where the start puts them)
    P_risk = exp(a_r) I, P_safe = exp(a_s) I                      (SPD by construction, eq. 46)
    reward = w_success success + w_spl SPL + w_time success (1 - t_success / T) - w_collision collision
             - w_final_error success min(final error / 10 px, 1)
    fitness(theta_i) = mean reward over the generation's scenes   (every member on the same scenes,
                                                                   keys and fault draws: paired)
    OpenAI-ES: antithetic pairs theta +- sigma eps, centred ranks (``shaping: ranks``) or the
    rewards minus the generation's mean (``shaping: centered``), Adam on theta (optax).

One generation runs ``population`` members x ``scenes`` scenes of one training family (round
robin over ``families``), each member one ``sim.run_batch`` of the same compiled program (the
parameters are traced data). Scenes of generation g come from seed ``seed + 1000 g + family``:
``generations x scenes`` distinct scenes over a run. Every ``val_every`` generations the mean
theta and the untrained start are scored on fixed held-out validation scenes of every family.
Checkpoints (orbax, ``learn/checkpoint.py``) after every generation: ``resume`` continues bit for
bit. Across processes (``covg_jax.distributed`` joined first, docs/scaling.md) every process builds
the same scenes and perturbations, each member's episodes are split over every process's devices
(``sim.run_batch`` on the global scene mesh, the metrics gathered to every process), so every
process computes the same fitness and update and they stay in lockstep; process 0 writes the
history, the curves and ``theta.json``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from covg_jax.config import Config, ConfigError, rule_field as _f
from covg_jax.control import adp, context
from covg_jax.control import controller as ctl
from covg_jax.sim import episode as sim
from covg_jax.sim import faults as flt
from covg_jax.sim import scoring, sweep


@dataclass(frozen=True)
class ESConfig:
    """The ``es`` section of an ES training file (every key checked by the strict loader)."""

    what: str = _f("context", choices=("context", "constant", "affine"))  # the RBF map, constants (kappa fixed), or the affine part
    generations: int = _f(32, ge=1)
    population: int = _f(8, ge=2)  # members per generation (antithetic pairs: even)
    scenes: int = _f(32, ge=1)  # fresh training scenes per generation
    sigma: float = _f(0.5, gt=0.0)  # perturbation scale of theta (logits and log-scales)
    lr: float = _f(0.15, gt=0.0)  # Adam step on theta
    seed: int = _f(20000, ge=0)  # training scenes: seed + 1000 g + family index
    val_seed: int = _f(30000, ge=0)  # held-out validation scenes (fixed over the run)
    val_scenes: int = _f(16, ge=1)  # per family
    val_every: int = _f(4, ge=1)  # generations
    steps: int = _f(0, ge=0)  # episode steps (0: the family config's sim.steps)
    w_success: float = _f(1.0, ge=0.0)
    w_spl: float = _f(1.0, ge=0.0)
    w_time: float = _f(1.0, ge=0.0)
    w_collision: float = _f(2.0, ge=0.0)
    w_final_error: float = _f(0.0, ge=0.0)  # per 10 px of final image error of a successful episode (capped at 1)
    keep: int = _f(3, ge=1)  # checkpoints kept
    # ranks: centred ranks within each generation (OpenAI-ES); every generation's step is alike,
    # however much reward its family has at stake. centered: the rewards minus the generation's
    # mean, unscaled, so a family where theta moves the outcome much (stress) outweighs one where
    # it moves it little (Adam sets the overall scale)
    shaping: str = _f("ranks", choices=("ranks", "centered"))
    # what: affine, theta's entry per feature f: slope, A_f itself; ends, the logit at c = 1 with
    # c_f = 0 (o = o(1) c_f + o(f at 0) (1 - c_f) for one feature): a family where c_f = 1 then
    # informs o(1) alone and one where c_f is near 0 mostly the other end, where a slope moved both
    affine_form: str = _f("ends", choices=("slope", "ends"))
    schedules: tuple[str, ...] = _f(context.SCHEDULES)  # the schedules theta moves (bias and block columns); the others stay neutral
    features: tuple[str, ...] = _f(context.FEATURES)  # what: affine: the features (rows of A) theta moves; the others' rows 0
    # what: affine, affine_form: ends: features whose end (the logits with that feature at 0) stays
    # where the start puts it (neutral: the default's schedule there) and is neither perturbed nor
    # updated; theta then learns the clean end c = 1 alone, and a lagging plant (m_motion near 0)
    # keeps the default's behaviour by construction
    fixed_ends: tuple[str, ...] = _f(())

    def _check(self, path: str) -> None:
        bad = [x for x in self.schedules if x not in context.SCHEDULES]
        if bad or not self.schedules or len(set(self.schedules)) != len(self.schedules):
            raise ConfigError(f"{path}.schedules", list(self.schedules),
                              f"a non-empty list of distinct schedules among {', '.join(context.SCHEDULES)}")
        bad = [x for x in self.features if x not in context.FEATURES]
        if bad or not self.features or len(set(self.features)) != len(self.features):
            raise ConfigError(f"{path}.features", list(self.features),
                              f"a non-empty list of distinct context features among {', '.join(context.FEATURES)}")
        bad = [x for x in self.fixed_ends if x not in self.features]
        if bad or len(set(self.fixed_ends)) != len(self.fixed_ends):
            raise ConfigError(f"{path}.fixed_ends", list(self.fixed_ends), "distinct features among es.features")
        if self.fixed_ends and not (self.what == "affine" and self.affine_form == "ends"):
            raise ConfigError(f"{path}.fixed_ends", list(self.fixed_ends), "needs what: affine and affine_form: ends")
        if self.population % 2:
            raise ConfigError(f"{path}.population", self.population, "must be even (antithetic pairs)")
        if self.val_seed == self.seed:
            raise ConfigError(f"{path}.val_seed", self.val_seed, "must differ from es.seed")


@dataclass(frozen=True)
class Distribution:
    """One training family: its config and whether its scenes are the configured one jittered."""

    name: str
    cfg: Config
    fixed: bool = False


# --------------------------------------------------------------------------------------------
# theta <-> parameters
# --------------------------------------------------------------------------------------------
N_CRITIC = 2  # log-scales of P_risk and P_safe


def _learned_block(esc: ESConfig, params: ctl.ControllerParams):
    """The context array theta carries beyond the bias: the RBF weights, the affine part, or none."""
    return {"context": params.context.weights, "affine": params.context.linear}.get(esc.what)


def _columns(esc: ESConfig) -> np.ndarray:
    """Indices (in ``context.SCHEDULES`` order) of the schedules theta moves."""
    return np.array([context.SCHEDULES.index(x) for x in esc.schedules], int)


def _rows(esc: ESConfig, params: ctl.ControllerParams) -> np.ndarray:
    """Rows of the learned block theta moves: every RBF centre, or the affine part's ``esc.features``."""
    if esc.what == "affine":
        return np.array([context.FEATURES.index(x) for x in esc.features], int)
    blk = _learned_block(esc, params)
    return np.arange(0 if blk is None else blk.shape[0])


def theta_size(esc: ESConfig, params: ctl.ControllerParams) -> int:
    return len(esc.schedules) * (1 + len(_rows(esc, params))) + N_CRITIC


def learned_mask(esc: ESConfig, params: ctl.ControllerParams) -> np.ndarray:
    """1 for the entries of theta the ES perturbs and updates, 0 for those it holds
    (``fixed_ends``: the logits with a fixed feature at 0)."""
    mask = np.ones(theta_size(esc, params))
    if not esc.fixed_ends:  # (what: context's rows are RBF centres, not features: none is held)
        return mask
    nb, rows = len(_columns(esc)), _rows(esc, params)
    held = np.array([context.FEATURES[f] in esc.fixed_ends for f in rows], bool)
    mask[nb + N_CRITIC:].reshape(len(rows), nb)[held] = 0.0  # the block's layout of params_of
    return mask


def initial_theta(esc: ESConfig, params: ctl.ControllerParams) -> np.ndarray:
    """theta of ``params`` (the critic taken as its mean log-eigenvalue times I; the context's
    bias and block entries of ``esc.schedules``). For ``what: affine`` theta's bias entries are the
    logits at the reference context c = 1 (every margin full, the plant doing what it is told),
    b + sum of the learned rows of A (a plain bias would move with every slope), and its block
    entries the slopes A (``affine_form: slope``) or the logits at c = 1 with one feature at 0
    (``ends``)."""
    cols, rows = _columns(esc), _rows(esc, params)
    nb = len(cols)
    th = np.zeros(theta_size(esc, params))
    th[:nb] = np.asarray(params.context.bias)[cols]
    th[nb] = float(np.mean(np.diag(np.asarray(params.critic.L_risk))))
    th[nb + 1] = float(np.mean(np.diag(np.asarray(params.critic.L_safe))))
    blk = _learned_block(esc, params)
    if blk is not None:
        sub = np.asarray(blk)[rows][:, cols]
        if esc.what == "affine":
            th[:nb] += sub.sum(axis=0)
            if esc.affine_form == "ends":  # the logit with feature f at 0, the others at 1
                sub = th[None, :nb] - sub
        th[nb + N_CRITIC:] = sub.reshape(-1)
    return th


def params_of(esc: ESConfig, base: ctl.ControllerParams, theta) -> ctl.ControllerParams:
    """The controller parameters of theta (the RBF risk map and the context centres from ``base``;
    the schedules outside ``esc.schedules`` neutral, and for ``what: affine`` the rows of A outside
    ``esc.features`` zero)."""
    cols, rows = _columns(esc), _rows(esc, base)
    nb = len(cols)
    theta = jnp.asarray(theta, base.context.bias.dtype)
    n = base.critic.L_risk.shape[0]
    eye = jnp.eye(n, dtype=theta.dtype)
    critic = adp.CriticParams(L_risk=theta[nb] * eye, L_safe=theta[nb + 1] * eye)
    sub = theta[nb + N_CRITIC:].reshape(len(rows), nb)
    if esc.what == "affine" and esc.affine_form == "ends":
        sub = theta[None, :nb] - sub  # A_f = o(c = 1) - o(c = 1 but c_f = 0)
    b = theta[:nb] - (sub.sum(axis=0) if esc.what == "affine" else 0.0)
    bias = jnp.zeros_like(base.context.bias).at[cols].set(b)

    def block(like, used: bool):
        z = jnp.zeros_like(like)
        return z.at[np.ix_(rows, cols)].set(sub) if used else z

    weights = block(base.context.weights, esc.what == "context")
    linear = block(base.context.linear, esc.what == "affine")
    return base.replace(critic=critic, context=base.context.replace(bias=bias, weights=weights, linear=linear))


# --------------------------------------------------------------------------------------------
# the closed-loop objective
# --------------------------------------------------------------------------------------------
@dataclass
class Batch:
    dist: Distribution
    run_cfg: Config
    scenes: object
    keys: object
    faults: object
    oracle_length_m: np.ndarray
    steps: int
    scored: np.ndarray  # (n,) bool: a valid scene with an oracle path (SPL is defined); the others do not count


def make_batch(d: Distribution, n: int, seed: int, steps: int = 0, dtype=jnp.float32) -> Batch:
    """Scenes, keys, fault draws and oracle lengths of ``n`` episodes of ``d`` from ``seed``."""
    cfg = d.cfg
    sc = sweep.make_scenes(cfg, n, seed, d.fixed, dtype)
    keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), 2), n)
    fp = flt.for_config(cfg, keys, dtype)
    run_cfg = sweep.run_config(cfg)  # one compiled program for every family of the same rates and sensors
    _, L = scoring.oracle_references(run_cfg, sc)  # +inf where the oracle has no path
    return Batch(d, run_cfg, sc, keys, fp, L, steps or cfg.sim.steps, np.asarray(sc.valid, bool) & np.isfinite(L))


def episode_rewards(esc: ESConfig, b: Batch, params: ctl.ControllerParams) -> dict[str, np.ndarray]:
    """Per-episode reward and its parts for ``params`` on batch ``b`` (:func:`rewards_of`)."""
    m = sim.run_batch(b.run_cfg, params, b.scenes, b.keys, steps=b.steps, mesh=sim.scene_mesh(), faults=b.faults)
    return rewards_of(esc, b, m)


def rewards_of(esc: ESConfig, b: Batch, m) -> dict[str, np.ndarray]:
    """The reward of every episode from its metrics ``m`` (``sim.run_batch``'s): NaN for a scene
    that is not ``b.scored`` (rejected, or without an oracle path: its SPL is undefined), which
    every member shares, so the fitness (:func:`fitness`) leaves it out for all of them alike.
    (A dense generation of 256 scenes held one such scene; its NaN reward made the whole
    generation's fitness, the update and theta NaN for the rest of the run.)"""
    success = np.asarray(m.success, bool)
    collision = np.asarray(m.collision, bool)
    spl = scoring.spl(success, m.path_length_m, b.oracle_length_m)
    T = b.steps * b.run_cfg.sim.dt
    t = np.where(success, np.asarray(m.time_to_success_s, float), T)
    r = (esc.w_success * success + esc.w_spl * spl + esc.w_time * success * (1.0 - np.minimum(t, T) / T)
         - esc.w_collision * collision
         - esc.w_final_error * success * np.clip(np.nan_to_num(np.asarray(m.final_error_px, float), nan=10.0) / 10.0, 0.0, 1.0))
    r = np.where(b.scored, r, np.nan)
    return {"reward": r, "success": success, "spl": spl, "collision": collision, "time_to_success_s": np.where(success, t, np.nan),
            "scored": b.scored}


def fitness(rewards: dict) -> tuple[float, float]:
    """``(mean reward, success rate)`` over the scored episodes (NaN, NaN if none is scored)."""
    k = rewards["scored"]
    if not np.any(k):
        return float("nan"), float("nan")
    return float(np.mean(rewards["reward"][k])), float(np.mean(rewards["success"][k]))


def es_gradient(fit: np.ndarray, eps: np.ndarray, sigma: float, shaping: str) -> np.ndarray | None:
    """The ES descent direction of -fitness from the members' fitness ``fit`` (population,) and
    their perturbations ``eps`` (population, dim): centred ranks or centred rewards (``shaping``).
    None where a fitness or the result is not finite: the run then skips the update (theta and
    Adam's state unchanged) rather than carrying a NaN into every later generation."""
    fit = np.asarray(fit, float)
    if not np.all(np.isfinite(fit)):
        return None
    w = centred_ranks(fit) if shaping == "ranks" else fit - fit.mean()
    grad = -(w @ eps) / (len(fit) * sigma)
    return grad if np.all(np.isfinite(grad)) else None


def centred_ranks(x: np.ndarray) -> np.ndarray:
    """Fitness shaping of OpenAI-ES: ranks mapped to [-0.5, 0.5] (ties share the mean rank)."""
    order = np.argsort(np.argsort(x, kind="stable"), kind="stable").astype(float)
    for v in np.unique(x):  # ties: the mean rank
        idx = x == v
        order[idx] = order[idx].mean()
    return order / max(len(x) - 1, 1) - 0.5


# --------------------------------------------------------------------------------------------
# the run
# --------------------------------------------------------------------------------------------
def _state(theta, opt_state, gen: int):
    return {"theta": jnp.asarray(theta, jnp.float32), "opt_state": opt_state, "generation": jnp.asarray(gen, jnp.int32)}


def train_es(dists: list[Distribution], esc: ESConfig, out: str | Path, base: ctl.ControllerParams | None = None,
             resume: bool = False, progress: bool = True, stop_after: int | None = None) -> dict:
    """Run (or resume) an ES training; write ``out/es/ckpt``, ``out/history.jsonl``,
    ``out/curves.csv``; return a summary with the final ``params`` (the mean theta)."""
    from covg_jax import distributed as dist
    from covg_jax.learn.checkpoint import Checkpointer

    if not dists:
        raise ConfigError("families", dists, "an ES run needs at least one training family")
    out = Path(out)
    cfg0 = dists[0].cfg
    base = ctl.init_params(cfg0, jnp.float32) if base is None else base
    theta0 = initial_theta(esc, base)
    opt = optax.adam(esc.lr)
    state = _state(theta0, opt.init(jnp.asarray(theta0, jnp.float32)), 0)
    if dist.enabled():
        out.mkdir(parents=True, exist_ok=True)
    dist.check_shared_folder(out)  # every process restores from and checkpoints into it
    writer = dist.is_writer()  # process 0 writes the history, the curves and theta.json; orbax writes each checkpoint once
    ck = Checkpointer(out / "es" / "ckpt", keep=esc.keep)
    hist_path = out / "history.jsonl"
    if resume:
        _, state, _ = ck.restore_latest(state)
    elif ck.scan()[0]:
        raise ConfigError("--out", str(out), "holds ES checkpoints already; pass --resume or choose another folder")
    out.mkdir(parents=True, exist_ok=True)
    if not resume and writer:
        hist_path.write_text("")
    val = [make_batch(d, esc.val_scenes, esc.val_seed + i, esc.steps) for i, d in enumerate(dists)]
    bar = None
    g0 = int(state["generation"])
    if progress and writer:
        from tqdm import tqdm

        bar = tqdm(total=esc.generations, initial=g0, unit="gen", desc=f"ES ({esc.what})")
    t0 = time.perf_counter()
    half = esc.population // 2
    mask = learned_mask(esc, base)
    done = 0
    def resume_note(missing=()) -> str:  # every completed generation is checkpointed as it completes
        g = int(state["generation"])
        return (f"; generation {g} is checkpointed: --resume continues there" if g > 0
                else "; no generation completed, nothing checkpointed: start the run again")

    dist.on_lost(resume_note)  # a stop from the heartbeat thread (a silent peer)
    try:
        for g in range(g0, esc.generations):
            if stop_after is not None and done >= stop_after:
                break
            theta = np.asarray(state["theta"], np.float64)
            rec: dict = {"generation": g}
            if g % esc.val_every == 0:
                rec.update(validate(esc, val, base, theta))
            fi = g % len(dists)
            b = make_batch(dists[fi], esc.scenes, esc.seed + 1000 * g + fi, esc.steps)
            rng = np.random.default_rng([esc.seed, g])
            eps = rng.standard_normal((half, theta.size))
            eps = np.concatenate([eps, -eps]) * mask  # held entries: no perturbation, so a zero gradient and no update
            fit = np.zeros(esc.population)
            succ = np.zeros(esc.population)
            for i in range(esc.population):
                fit[i], succ[i] = fitness(episode_rewards(esc, b, params_of(esc, base, theta + esc.sigma * eps[i])))
            grad = es_gradient(fit, eps, esc.sigma, esc.shaping)  # descent direction of -fitness
            if grad is None:  # skipped: theta and the optimizer state stay
                state = _state(state["theta"], state["opt_state"], g + 1)
            else:
                upd, opt_state = opt.update(jnp.asarray(grad, jnp.float32), state["opt_state"], state["theta"])
                state = _state(optax.apply_updates(state["theta"], upd), opt_state, g + 1)
            ck.save(g + 1, state)
            rec.update(family=dists[fi].name, scored_scenes=int(np.sum(b.scored)), skipped=grad is None,
                       fitness_mean=float(fit.mean()), fitness_max=float(fit.max()),
                       success_mean=float(succ.mean()), grad_norm=float("nan") if grad is None else float(np.linalg.norm(grad)),
                       theta_norm=float(np.linalg.norm(np.asarray(state["theta"]))), wall_s=round(time.perf_counter() - t0, 1))
            if writer:
                with open(hist_path, "a") as f:
                    f.write(json.dumps(rec) + "\n")
            done += 1
            if bar is not None:
                bar.set_postfix(fit=f"{fit.mean():.3f}", val=f"{rec.get('val_success', float('nan')):.3f}", refresh=False)
                bar.update(1)
        final = int(state["generation"])
        theta = np.asarray(state["theta"], np.float64)
        rec = {"generation": final, "final": True}
        if final >= esc.generations:
            rec.update(validate(esc, val, base, theta))
            if writer:
                with open(hist_path, "a") as f:
                    f.write(json.dumps(rec) + "\n")
    except Exception as exc:  # noqa: BLE001 - across processes a failed collective means a lost peer
        if not dist.enabled() or isinstance(exc, ConfigError):
            raise
        raise dist.restate(exc, "stopping" + resume_note()) from None
    finally:
        dist.on_lost(None)
        if bar is not None:
            bar.close()
        ck.close()
    if not writer:
        return {"generations": final, "interrupted": final < esc.generations, "params": params_of(esc, base, theta)}
    write_curves(out)
    (out / "theta.json").write_text(json.dumps({"what": esc.what, "generation": final, "theta": theta.tolist()}) + "\n")
    return {"generations": final, "interrupted": final < esc.generations, "theta_norm": float(np.linalg.norm(theta)),
            "params": params_of(esc, base, theta), "wall_s": time.perf_counter() - t0, **{k: v for k, v in rec.items() if k.startswith("val")}}


def validate(esc: ESConfig, val: list[Batch], base: ctl.ControllerParams, theta) -> dict:
    """Held-out closed-loop figures of the mean theta, over every family's validation scenes."""
    parts = [episode_rewards(esc, b, params_of(esc, base, theta)) for b in val]
    cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    k = cat["scored"]  # the scored scenes only (a scene without an oracle path has no SPL)
    reward, success = fitness(cat)
    out = {"val_reward": reward, "val_success": success,
           "val_spl": float(np.mean(cat["spl"][k])), "val_collision": float(np.mean(cat["collision"][k]))}
    by_name: dict = {}
    for b, p in zip(val, parts):  # a family listed twice (weighted round robin) pools its scenes
        by_name.setdefault(b.dist.name, []).append(p["success"][p["scored"]])
    for name, xs in by_name.items():
        out[f"val_success_{name}"] = float(np.mean(np.concatenate(xs)))
    return out


def write_curves(out: Path) -> None:
    """``curves.csv`` and ``curves.png`` from ``history.jsonl``: training fitness per generation and
    the held-out success and SPL at the validation points."""
    hist = [json.loads(l) for l in (out / "history.jsonl").read_text().splitlines() if l.strip()]
    if not hist:
        return
    keys = sorted({k for h in hist for k in h if k not in ("family", "final")})
    with open(out / "curves.csv", "w") as f:
        f.write(",".join(keys) + "\n")
        for h in hist:
            f.write(",".join(str(h.get(k, "")) for k in keys) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    tr = [h for h in hist if "fitness_mean" in h]
    fams = list(dict.fromkeys(h.get("family", "") for h in tr))  # one line per family: their rewards differ by ~1
    for i, fam in enumerate(fams):
        hs = [h for h in tr if h.get("family", "") == fam]
        col = plt.get_cmap("tab10")(i % 10)
        ax[0].plot([h["generation"] for h in hs], [h["fitness_mean"] for h in hs], "o-", color=col, label=f"{fam}: population mean")
        ax[0].plot([h["generation"] for h in hs], [h["fitness_max"] for h in hs], "^:", color=col, alpha=0.6, label=f"{fam}: best member")
    ax[0].set_xlabel("generation")
    ax[0].set_ylabel("training reward (per episode, that generation's family)")
    ax[0].legend(fontsize=7)
    va = [h for h in hist if "val_success" in h]
    ax[1].plot([h["generation"] for h in va], [h["val_success"] for h in va], "o-", label="held-out success")
    ax[1].plot([h["generation"] for h in va], [h["val_spl"] for h in va], "s-", label="held-out SPL")
    ax[1].set_xlabel("generation")
    ax[1].legend()
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=110)
    plt.close(fig)


__all__ = ["ESConfig", "Distribution", "theta_size", "initial_theta", "params_of", "make_batch", "episode_rewards", "rewards_of",
           "fitness", "es_gradient",
           "centred_ranks", "train_es", "validate", "write_curves"]
