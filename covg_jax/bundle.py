"""Deployable bundles of trained CoVG-MPC parameters: the format, its checks, and the default
parameter lookup that sweeps, training and deployment share (docs/export.md).

    write_bundle(path, cfg, params)                      # or: covg export TRAIN_DIR --out BUNDLE
    manifest, cfg, params = load_bundle(path)            # verified (BundleError says what is wrong)
    params = default_params(cfg, dtype)                  # committed bundle in checkpoints/ or None

A bundle is a folder (format version :data:`FORMAT_VERSION`):

* ``params.npz``: the learnable parameters (eq. 44 RBF map, eq. 46 critic logs ``L = logm(P)``) as
  plain float64 arrays (``numpy.savez``; read with ``allow_pickle=False``), named
  ``rbf.centres, rbf.log_widths, rbf.weights, rbf.bias, critic.L_risk, critic.L_safe`` and the
  context map (D10-D11) ``ctx.centres, ctx.log_widths, ctx.weights, ctx.bias, ctx.linear``;
* ``manifest.json``: format version, library and jax versions, the full config, each array's shape
  and dtype, a SHA-256 content hash of the arrays, the source checkpoint, and the serialized
  function's file, dtype, hash and flat signature;
* ``step_<dtype>.jaxexport`` (optional): the jitted controller step serialized with ``jax.export``,
  with flat array inputs/outputs (no custom pytree registration needed to call it):
  ``f(*param_leaves, *carry, *obs_leaves, s_star, Z_star) -> carry'``, the carry ``(u, state,
  {kappa, td_delta, qp_status, flags})`` packed one buffer per dtype (:func:`deployed_step`).

Loading checks, in order, and refuses with a :class:`BundleError` naming what is wrong: the
manifest exists and parses; the format version; every array named by the manifest and by the
config is present; shapes and dtypes match the manifest and the config; the content hash; and for
the function, its file hash.
"""

from __future__ import annotations

import hashlib
import json
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from covg_jax import __version__
from covg_jax.control import adp, context, controller as ctl, packing
from covg_jax.model import lidar as lidar_mod
from covg_jax.config import Config, config_from_dict, config_to_dict, replace
from covg_jax.fsutil import atomic_folder

FORMAT_VERSION = 3  # 3: the context map's 8th feature (m_motion) and affine part ctx.linear (D11);
# 2: the context map's arrays ctx.* (docs/controller.md D10); 1 had rbf.* and critic.* only
PARAM_NAMES = ("rbf.centres", "rbf.log_widths", "rbf.weights", "rbf.bias", "critic.L_risk", "critic.L_safe",
               "ctx.centres", "ctx.log_widths", "ctx.weights", "ctx.bias", "ctx.linear")
_NAMES_OF_VERSION = {1: PARAM_NAMES[:6], 2: PARAM_NAMES[:10]}  # the arrays (in hash order) of the older formats
_GROUPS = {"rbf": ("rbf", adp.RBFParams), "critic": ("critic", adp.CriticParams), "ctx": ("context", context.ContextParams)}
CHECKPOINTS_DIR = Path(__file__).resolve().parent.parent / "checkpoints"


class BundleError(ValueError):
    """A bundle cannot be used: the message names the file, array or field and what is wrong."""


# --------------------------------------------------------------------------------------------
# Parameters <-> named arrays
# --------------------------------------------------------------------------------------------


def param_arrays(params: ctl.ControllerParams) -> dict[str, np.ndarray]:
    p = jax.device_get(params)
    out = {}
    for n in PARAM_NAMES:
        group, field = n.split(".")
        out[n] = np.asarray(getattr(getattr(p, _GROUPS[group][0]), field), np.float64)
    return out


def params_from_arrays(arrays: dict[str, np.ndarray], dtype=jnp.float64) -> ctl.ControllerParams:
    a = {k: jnp.asarray(v, dtype) for k, v in arrays.items()}
    groups = {}
    for g, (attr, cls) in _GROUPS.items():
        groups[attr] = cls(**{n.split(".")[1]: a[n] for n in PARAM_NAMES if n.split(".")[0] == g})
    return ctl.ControllerParams(**groups)


def arrays_hash(arrays: dict[str, np.ndarray], names: tuple[str, ...] = PARAM_NAMES) -> str:
    """SHA-256 over (name, dtype, shape, C-order bytes) in ``names`` order (:data:`PARAM_NAMES`; an
    older format's names for its own hash)."""
    h = hashlib.sha256()
    for n in names:
        a = np.ascontiguousarray(arrays[n])
        h.update(n.encode())
        h.update(str(a.dtype).encode())
        h.update(repr(tuple(a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def expected_shapes(cfg: Config) -> dict[str, tuple[int, ...]]:
    """Array shapes implied by the config (``controller.adp.num_centres``, 8 features)."""
    return {k: tuple(v.shape) for k, v in param_arrays(ctl.init_params(cfg, jnp.float32)).items()}


# --------------------------------------------------------------------------------------------
# The flat step function (what jax.export serializes)
# --------------------------------------------------------------------------------------------


def _templates(cfg: Config, dtype):
    params = ctl.init_params(cfg, dtype)
    B = cfg.lidar.num_beams
    obs = ctl.Observation(
        s=jnp.zeros(8, dtype), visible=jnp.zeros(4, bool),
        lidar=lidar_mod.LidarScan(angles=jnp.zeros(B, dtype), ranges=jnp.zeros(B, dtype), hit=jnp.zeros(B, bool), points=jnp.zeros((B, 2), dtype)),
        state=jnp.zeros(5, dtype),
    )
    cstate = ctl.init_state(cfg, params, obs, dtype)
    return params, cstate, obs


# the diagnostics the deployed step returns: these StepInfo fields, then adp.critic_health of the
# new state (for the guard)
_STEP_FIELDS = ("kappa", "td_delta", "qp_status", "flags")
STEP_INFO = _STEP_FIELDS + ("critic_spread", "critic_asym")


def _info(cstate, info) -> dict:
    spread, asym = adp.critic_health(cstate.critic, cstate.critic_eig)
    return {**{k: getattr(info, k) for k in _STEP_FIELDS}, "critic_spread": spread, "critic_asym": asym}


def initial_carry(layout: packing.Layout, cstate) -> tuple:
    """The deployed step's first carry: ``cstate`` with a zero command and zero diagnostics (traceable)."""
    zero = layout.unpack(layout.zeros())
    return layout.pack((zero[0], cstate, zero[2]))


def deployed_step(cfg: Config, dtype, system=None):
    """``(f, avals, layout, treedefs)``: the controller step as deployed (``OnlineController``, and
    what ``jax.export`` serializes). ``f(*param_leaves, *carry, *observation_leaves, s_star, Z_star)
    -> carry'``, where the carry is ``(u, ControllerState, {STEP_INFO})`` packed into one buffer per
    dtype by ``layout`` (``control/packing.py``: a call pays per output buffer, ~7 us each; the
    unpacked step returned ~45). The step reads only the carry's controller state; ``u`` and the
    diagnostics are its outputs. ``treedefs``: ``(params, observation, n_params, n_obs)``."""
    params, cstate, obs = _templates(cfg, dtype)
    lp, tp = jax.tree_util.tree_flatten(params)
    lo, to = jax.tree_util.tree_flatten(obs)
    n_p, n_o = len(lp), len(lo)
    s_star, Z_star = jnp.zeros(8, dtype), jnp.zeros(4, dtype)
    # the diagnostics are scalars: the status and flags int32, the rest in the controller's dtype
    # (declared, not traced: tracing the step for them cost 1-4 s per controller built; Layout.pack
    # refuses a leaf of another shape)
    info = {k: jnp.zeros((), jnp.int32 if k in ("qp_status", "flags") else dtype) for k in STEP_INFO}
    carry = (jnp.zeros(4, dtype), cstate, info)
    layout = packing.Layout.of(carry)
    nb = len(layout.sizes)

    def f(*flat):
        p = jax.tree_util.tree_unflatten(tp, flat[:n_p])
        c = layout.unpack(flat[n_p:n_p + nb])[1]
        o = jax.tree_util.tree_unflatten(to, flat[n_p + nb:n_p + nb + n_o])
        u, c1, inf = ctl.step(cfg, p, c, o, flat[-2], flat[-1], system)
        return layout.pack((u, c1, _info(c1, inf)))

    avals = [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in lp] + layout.avals() + \
        [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in (*lo, s_star, Z_star)]
    return f, avals, layout, (tp, to, n_p, n_o)


def serialize_step(cfg: Config, dtype) -> tuple[bytes, dict]:
    f, avals, _, _ = deployed_step(cfg, dtype)
    exp = jax.export.export(jax.jit(f))(*avals)
    sig = {"inputs": [[list(a.shape), str(a.dtype)] for a in avals], "outputs": [[list(a.shape), str(a.dtype)] for a in exp.out_avals]}
    return exp.serialize(), sig


# --------------------------------------------------------------------------------------------
# Writing and loading bundles
# --------------------------------------------------------------------------------------------


def _sha(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()


def write_bundle(path: str | Path, cfg: Config, params: ctl.ControllerParams, dtype: str | tuple = "float64",
                 with_function: bool = True, source: dict | None = None) -> Path:
    """Write a bundle folder atomically (a temporary sibling folder renamed into place).

    ``dtype``: the bundle's default dtype, or a tuple of dtypes (the first is the default), one
    serialized step function each."""
    dtypes = (dtype,) if isinstance(dtype, str) else tuple(dtype)
    for d in dtypes:
        if d not in ("float64", "float32"):
            raise BundleError(f"dtype: must be 'float64' or 'float32' (got {d!r})")
    if "float64" in dtypes:
        jax.config.update("jax_enable_x64", True)
    dtype = dtypes[0]
    path = Path(path)
    arrays = param_arrays(params)
    exp_shapes = expected_shapes(cfg)
    for n in PARAM_NAMES:
        if arrays[n].shape != exp_shapes[n]:
            raise BundleError(f"parameter {n}: shape {arrays[n].shape} does not match the config's {exp_shapes[n]}")
    man = {
        "format_version": FORMAT_VERSION,
        "library": "covg_jax",
        "library_version": __version__,
        "jax_version": jax.__version__,
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "config": config_to_dict(cfg),
        "arrays": {n: {"shape": list(arrays[n].shape), "dtype": str(arrays[n].dtype)} for n in PARAM_NAMES},
        "content_sha256": arrays_hash(arrays),
        "config_sha256": config_hash(config_to_dict(cfg)),
        "dtype": dtype,
        "source": source or {},
        "functions": {},
    }
    with atomic_folder(path, "tmp") as tmp:
        np.savez(tmp / "params.npz", **arrays)
        for d in dtypes if with_function else ():
            blob, sig = serialize_step(cfg, jnp.float64 if d == "float64" else jnp.float32)
            fname = f"step_{d}.jaxexport"
            (tmp / fname).write_bytes(blob)
            man["functions"][d] = {"file": fname, "dtype": d, "sha256": _sha(blob), "signature": sig,
                                   "calling": "f(*param_leaves, *state_leaves, *obs_leaves, s_star, Z_star) -> (u, *state_leaves, kappa, td_delta, qp_status, flags)"}
        (tmp / "manifest.json").write_text(json.dumps(man, indent=1) + "\n")
    return path


def read_manifest(path: str | Path) -> dict:
    """The parsed ``manifest.json`` of a bundle, its format version and field types checked
    (:class:`BundleError` names the field: a loader may index every field it checks here)."""
    path = Path(path)
    mp = path / "manifest.json"
    if not mp.exists():
        raise BundleError(f"{path}: not a bundle (manifest.json missing)")
    if not mp.is_file():
        raise BundleError(f"{mp}: not a regular file")
    try:
        man = json.loads(mp.read_bytes().decode("utf-8"))
    except OSError as exc:
        raise BundleError(f"{mp}: cannot be read ({exc.strerror})") from exc
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BundleError(f"{mp}: manifest is not valid JSON ({exc})") from exc
    except RecursionError as exc:
        raise BundleError(f"{mp}: manifest is not valid JSON (nested too deeply)") from exc
    if not isinstance(man, dict):
        raise BundleError(f"{mp}: manifest must be a JSON object")
    v = man.get("format_version")
    if v != FORMAT_VERSION or type(v) is not int:  # true == 1 and 1.0 == 1 in Python, not format versions
        what = {1: "predates the context map", 2: "predates the context map's motion feature"}
        hint = (f" (a version-{v} bundle {what[v]}: re-export it, `covg export CHECKPOINT`, or "
                "upgrade it with `python -m covg_jax.bundle upgrade BUNDLE`)") if type(v) is int and v in what else ""
        raise BundleError(f"{path}: format_version {v!r} is not supported (this library reads format version {FORMAT_VERSION}){hint}")
    for k in ("config", "arrays", "content_sha256"):
        if k not in man:
            raise BundleError(f"{mp}: manifest field {k!r} missing")
    for k, tp, what in (("config", dict, "an object"), ("arrays", dict, "an object"), ("content_sha256", str, "a string")):
        if not isinstance(man[k], tp):
            raise BundleError(f"{mp}: manifest field {k!r} must be {what} (got {type(man[k]).__name__})")
    for n, m in man["arrays"].items():
        if n not in PARAM_NAMES:
            raise BundleError(f"{mp}: manifest lists an unknown array {n!r} (expected {list(PARAM_NAMES)})")
        if not (isinstance(m, dict) and isinstance(m.get("shape"), list) and isinstance(m.get("dtype"), str)
                and all(type(x) is int and x >= 0 for x in m["shape"])):
            raise BundleError(f"{mp}: manifest field arrays[{n!r}] must be {{\"shape\": [ints >= 0], \"dtype\": \"...\"}} (got {str(m)[:80]})")
    if man.get("dtype", "float64") not in ("float64", "float32"):
        raise BundleError(f"{mp}: manifest field 'dtype' must be 'float64' or 'float32' (got {str(man['dtype'])[:40]})")
    fns = man.get("functions")
    if fns is not None and not isinstance(fns, dict):
        raise BundleError(f"{mp}: manifest field 'functions' must be an object (got {type(fns).__name__})")
    for d, fn in (fns or {}).items():
        ok = isinstance(fn, dict) and all(isinstance(fn.get(k), str) for k in ("file", "sha256", "dtype"))
        if not ok or fn["dtype"] not in ("float64", "float32"):
            raise BundleError(f"{mp}: manifest field functions[{d!r}] must name its file, sha256 and dtype (float64 or float32) (got {str(fn)[:80]})")
        if fn["file"] in ("", ".", "..") or "/" in fn["file"] or "\\" in fn["file"] or "\0" in fn["file"]:
            raise BundleError(f"{mp}: manifest field functions[{d!r}].file must be a file name inside the bundle (got {fn['file'][:80]!r})")
    return man


def config_hash(config: dict) -> str:
    """SHA-256 of a manifest's ``config`` object (canonical JSON: sorted keys, no spaces)."""
    return hashlib.sha256(json.dumps(config, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def load_bundle(path: str | Path, dtype=jnp.float64) -> tuple[dict, Config, ctl.ControllerParams]:
    """``(manifest, cfg, params)`` from a verified bundle (see the module docstring for the checks)."""
    path = Path(path)
    man = read_manifest(path)
    want = man.get("config_sha256")
    if not isinstance(want, str):
        raise BundleError(f"{path}: manifest has no config_sha256 (the config must be hash-protected; re-export the bundle)")
    try:
        got = config_hash(man["config"])
    except (TypeError, ValueError, RecursionError) as exc:
        raise BundleError(f"{path}: manifest config cannot be hashed: {exc}") from None
    if got != want:
        raise BundleError(f"{path}: config hash mismatch: the manifest config hashes to {got[:16]}..., the manifest says {want[:16]}...")
    try:
        cfg = manifest_config(man)
    except Exception as exc:  # noqa: BLE001 - ConfigError names the field
        raise BundleError(f"{path}: manifest config is not valid: {exc}") from exc
    npz = path / "params.npz"
    if not npz.exists():
        raise BundleError(f"{path}: params.npz missing")
    try:
        with np.load(npz, allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k]) for k in z.files}
    except Exception as exc:  # noqa: BLE001
        raise BundleError(f"{npz}: cannot be read as a plain npz ({type(exc).__name__}: {exc})") from exc
    for n in PARAM_NAMES:
        if n not in man["arrays"]:
            raise BundleError(f"{path}: manifest lists no array {n!r}")
        if n not in arrays:
            raise BundleError(f"{path}: missing array {n!r} in params.npz")
        a, m = arrays[n], man["arrays"][n]
        if list(a.shape) != list(m["shape"]):
            raise BundleError(f"{path}: array {n!r} has shape {a.shape}, the manifest says {tuple(m['shape'])}")
        if str(a.dtype) != m["dtype"]:
            raise BundleError(f"{path}: array {n!r} has dtype {a.dtype}, the manifest says {m['dtype']}")
        if a.dtype != np.float64:  # the format holds float64 (isfinite would raise on strings; complex would be cut)
            raise BundleError(f"{path}: array {n!r} has dtype {a.dtype}; bundle arrays are float64")
        if not np.all(np.isfinite(a)):
            raise BundleError(f"{path}: array {n!r} has non-finite values")
    n_c = cfg.controller.adp.num_centres
    if arrays["rbf.centres"].shape[:1] != (n_c,):
        # before expected_shapes: it builds arrays of the config's size (a manifest must not make it huge)
        raise BundleError(f"{path}: array 'rbf.centres' has shape {arrays['rbf.centres'].shape}, the config implies {n_c} centres (controller.adp.num_centres)")
    try:
        exp_shapes = expected_shapes(cfg)
    except ValueError as exc:  # a config the parameter layout does not accept
        raise BundleError(f"{path}: manifest config implies no parameter layout: {exc}") from exc
    for n in PARAM_NAMES:
        if tuple(arrays[n].shape) != exp_shapes[n]:
            raise BundleError(f"{path}: array {n!r} has shape {arrays[n].shape}, the config implies {exp_shapes[n]}")
    extra = sorted(set(arrays) - set(PARAM_NAMES))
    if extra:
        raise BundleError(f"{path}: unexpected arrays {extra} in params.npz")
    h = arrays_hash(arrays)
    if h != man["content_sha256"]:
        raise BundleError(f"{path}: content hash mismatch: arrays hash to {h[:16]}..., the manifest says {str(man['content_sha256'])[:16]}...")
    return man, cfg, params_from_arrays(arrays, dtype)


def load_function(path: str | Path, man: dict | None = None, dtype: str | None = None):
    """The deserialized ``jax.export.Exported`` step of a bundle (hash-checked), for ``dtype``
    (default: the bundle's)."""
    path = Path(path)
    man = read_manifest(path) if man is None else man
    fns = man.get("functions") or {}
    if not isinstance(fns, dict):
        raise BundleError(f"{path}: manifest field 'functions' must be an object (got {type(fns).__name__})")
    if not fns:
        raise BundleError(f"{path}: the bundle has no serialized function (exported with --no-function)")
    dtype = dtype or man.get("dtype")
    fn = fns.get(dtype) if isinstance(dtype, str) else None
    if fn is None:
        raise BundleError(f"{path}: no serialized function for dtype {dtype} (the bundle has {sorted(fns)})")
    if not (isinstance(fn, dict) and all(isinstance(fn.get(k), str) for k in ("file", "sha256", "dtype"))) or "/" in fn["file"]:
        raise BundleError(f"{path}: manifest field functions[{dtype!r}] must name a file inside the bundle, its sha256 and dtype")
    fp = path / fn["file"]
    if not fp.exists():
        raise BundleError(f"{path}: serialized function file {fn['file']!r} missing")
    try:
        blob = fp.read_bytes()
    except OSError as exc:  # a folder in its place, unreadable
        raise BundleError(f"{path}: serialized function file {fn['file']!r} cannot be read ({exc.strerror})") from exc
    if _sha(blob) != fn["sha256"]:
        raise BundleError(f"{path}: serialized function {fn['file']!r} hash mismatch")
    if fn["dtype"] == "float64":
        jax.config.update("jax_enable_x64", True)
    try:
        exp = jax.export.deserialize(bytearray(blob))
    except Exception as exc:  # noqa: BLE001 - a blob whose hash matches but that is no jax.export function
        raise BundleError(f"{path}: serialized function {fn['file']!r} cannot be deserialized ({type(exc).__name__}: {str(exc)[:200]})") from exc
    sig = fn.get("signature")
    if isinstance(sig, dict) and "inputs" in sig:
        got = [[list(a.shape), str(a.dtype)] for a in exp.in_avals]
        if got != sig["inputs"]:
            raise BundleError(f"{path}: serialized function {fn['file']!r} takes inputs {got[:2]}..., the manifest signature says {str(sig['inputs'])[:80]}")
    return exp


# --------------------------------------------------------------------------------------------
# Default parameters for sweeps
# --------------------------------------------------------------------------------------------

# What the learned parameters depend on: the camera, robot and lidar, the control period, and the
# CoVG-MPC cost and guidance settings below. Not compared: the controller's name, the QP solver's
# numerics (controller.qp: iteration caps, loop kind, tolerances change how exactly the same QP is
# solved, not the cost the parameters were fitted for), the baselines' sections (ibvs, ppc,
# mpc_hc, ...), sim.steps, seeds, the scene and batching.
COVG_CONTROLLER_KEYS = ("guidance", "horizon", "q_track", "q_theta", "r", "s", "gain_k", "alpha", "mu", "lambda_g", "lambda_b",
                        "pixel_scale", "border_band_px", "border_gain", "unreliable_weight", "corridor_speed_limit",
                        "vicg", "adp", "depth")


# sensor noise levels are conditions a bundle is trained or run under (as ``sim.pixel_noise_std``
# and ``faults.*``, never part of the match), not what its parameters are for: the ES bundle is
# trained over the realistic family's 1 cm of lidar range noise and applies there
CONDITION_KEYS = {"lidar": ("range_noise_std",)}


def _param_relevant(d: dict) -> dict:
    c = {k: d["controller"].get(k) for k in COVG_CONTROLLER_KEYS}
    c["guidance"] = d["controller"].get("guidance")
    lidar = {k: v for k, v in d["lidar"].items() if k not in CONDITION_KEYS["lidar"]}
    return {"camera": d["camera"], "robot": d["robot"], "lidar": lidar, "controller": c, "dt": d["sim"]["dt"]}


def manifest_config(man: dict) -> Config:
    """The config a bundle was trained with. A manifest from before the ``controller.guidance``
    section existed was trained under paper A's VICG guidance (``covg_mpc_paper``), whatever the
    loader's default guidance is now."""
    cfg = config_from_dict(man["config"])
    if "guidance" not in man["config"].get("controller", {}):
        cfg = replace(cfg, **{"controller.guidance.mode": "vicg"})
    return cfg


def compatible(cfg: Config, bundle_cfg: Config) -> bool:
    """True when a bundle trained with ``bundle_cfg`` applies to ``cfg`` unchanged: the same camera,
    robot, lidar (its noise level aside, :data:`CONDITION_KEYS`), ``sim.dt`` and CoVG-MPC settings."""
    a = json.loads(json.dumps(_param_relevant(config_to_dict(cfg))))
    b = json.loads(json.dumps(_param_relevant(config_to_dict(bundle_cfg))))
    return a == b


def default_params(cfg: Config, dtype=jnp.float32, directory: str | Path | None = None) -> ctl.ControllerParams | None:
    """The committed trained parameters (``checkpoints/*/``) whose config matches ``cfg`` in the
    camera, robot and lidar sections, ``sim.dt`` and the CoVG-MPC controller settings
    (:data:`COVG_CONTROLLER_KEYS`); ``None`` if none does. A committed bundle that fails its checks is warned about and skipped."""
    d = Path(directory) if directory is not None else CHECKPOINTS_DIR
    if not d.is_dir():
        return None
    for b in sorted(p for p in d.iterdir() if (p / "manifest.json").exists()):
        try:
            man = read_manifest(b)
            if not compatible(cfg, manifest_config(man)):
                continue
            _, _, params = load_bundle(b, dtype)
        except Exception as exc:  # noqa: BLE001 - a broken bundle must not break a sweep
            warnings.warn(f"skipping bundle {b}: {exc}", stacklevel=2)
            continue
        return params
    return None




def upgrade_bundle(path: str | Path, dtype: str | tuple | None = None) -> Path:
    """Rewrite a format-version-1 or -2 bundle as the current version in place: its arrays verified
    against its old content hash, then what the newer formats add, each neutral so that the
    controller it was trained for is unchanged: a version-1 bundle gets the neutral context map; a
    version-2 map gets the 8th centre coordinate (the neutral 8-feature map's, whose first 7
    columns are the 7-feature map's) and a zero affine part ``ctx.linear`` (D11). The step functions are
    re-serialized."""
    path = Path(path)
    jax.config.update("jax_enable_x64", True)  # the arrays are float64: without it they were rounded to float32
    man = json.loads((path / "manifest.json").read_text())
    v = man.get("format_version")
    if type(v) is not int or v not in _NAMES_OF_VERSION:
        raise BundleError(f"{path}: format_version {v!r}: only version-1 and -2 bundles are upgraded")
    with np.load(path / "params.npz", allow_pickle=False) as z:
        arrays = {k: np.asarray(z[k]) for k in z.files}
    if arrays_hash(arrays, _NAMES_OF_VERSION[v]) != man["content_sha256"]:
        raise BundleError(f"{path}: content hash mismatch: the version-{v} arrays are not the ones the manifest names")
    cfg = config_from_dict(man["config"])
    neutral = param_arrays(ctl.init_params(cfg, jnp.float64))
    if v == 1:
        arrays.update({n: neutral[n] for n in PARAM_NAMES if n.startswith("ctx.")})
    else:  # the neutral map's centres extend the 7-feature ones (the same Halton set, one more column)
        c = arrays["ctx.centres"]
        arrays["ctx.centres"] = np.concatenate([c, neutral["ctx.centres"][:, c.shape[1]:]], axis=1)
        arrays["ctx.linear"] = neutral["ctx.linear"]
    params = params_from_arrays(arrays, jnp.float64)
    src = dict(man.get("source", {}))
    before = src.get("upgraded_from_format", [])
    src["upgraded_from_format"] = (before if isinstance(before, list) else [before]) + [v]
    return _rewrite(path, man, cfg, params, src, dtype)


def _rewrite(path: Path, man: dict, cfg: Config, params: ctl.ControllerParams, source: dict, dtype=None) -> Path:
    """``path`` written again with ``params``, the manifest's dtypes (or ``dtype``) and its step
    functions re-serialized if it had any."""
    dtypes = dtype or tuple(man.get("functions", {})) or man.get("dtype", "float64")
    return write_bundle(path, cfg, params, dtypes, with_function=bool(man.get("functions")), source=source)


def refresh_functions(path: str | Path) -> Path:
    """Re-serialize the step functions of a current-format bundle in place, its arrays verified
    (:func:`load_bundle`) and kept bit for bit: for a bundle written before the controller
    state's layout changed (the serialized step's flat signature is the state's leaves; 2026-12-24:
    the carried eigendecomposition of the critic, ``ControllerState.critic_eig``)."""
    path = Path(path)
    jax.config.update("jax_enable_x64", True)
    man, cfg, params = load_bundle(path, jnp.float64)
    return _rewrite(path, man, cfg, params, dict(man.get("source", {})))


if __name__ == "__main__":  # python -m covg_jax.bundle upgrade|refresh BUNDLE [BUNDLE ...]
    import sys

    if len(sys.argv) < 3 or sys.argv[1] not in ("upgrade", "refresh"):
        sys.exit("usage: python -m covg_jax.bundle upgrade|refresh BUNDLE [BUNDLE ...]\n"
                 "  upgrade: a format-1 or -2 bundle to the current format; refresh: re-serialize a current bundle's step functions")
    for b in sys.argv[2:]:
        print(f"upgraded {upgrade_bundle(b)}" if sys.argv[1] == "upgrade" else f"refreshed {refresh_functions(b)}")
