"""Property-based fuzzing of the config loader (covg_jax/config.py, docs/robustness_fuzz.md).

Property: ``load_config`` / ``config_from_dict`` / ``resolve_config`` / ``replace`` either return a
valid :class:`Config` (finite numbers, 64-bit integers, which round-trips through
``config_to_dict`` and YAML) or raise :class:`ConfigError` whose ``path`` names the offending field;
never another exception (TypeError, KeyError, RecursionError, UnicodeDecodeError, ...).

Inputs: random YAML text and bytes, random nested dicts, and mutations of the real configs
(``configs/paper_sim.yaml``, ``configs/hardware.yaml``): deleted keys, unknown keys, changed types,
NaN / inf / huge / negative numbers, strings for numbers, wrong list lengths, truncated or
byte-flipped YAML text, YAML anchors and aliases (also recursive ones), an empty file.

The example count comes from the hypothesis profile (tests/conftest.py): "ci" by default,
"long" in experiments/fuzz_long.py.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import re
import tempfile
import typing
from pathlib import Path

import pytest
import yaml
from hypothesis import example, given, strategies as st

from covg_jax import config as C
from covg_jax.learn import train
from covg_jax.config import Config, ConfigError, config_from_dict, config_to_dict, load_config, replace, resolve_config

ROOT = Path(__file__).resolve().parent.parent
REAL = {name: yaml.safe_load((ROOT / "configs" / f"{name}.yaml").read_text()) for name in ("paper_sim", "hardware")}
TMP = Path(tempfile.mkdtemp(prefix="fuzz_config_"))

# --------------------------------------------------------------------------------------------
# The property
# --------------------------------------------------------------------------------------------

# cross-section rules: an error at this path may come from a change in these sections
CROSS_SECTION = {"lidar.corridor_half_width": {"robot", "lidar"}}
_TOKEN = re.compile(r"([^.\[\]]+)|\[(\d+)\]")


def _tokens(path: str) -> list:
    return [int(i) if i else k for k, i in _TOKEN.findall(path)]


def dotted(parts: tuple) -> str:
    """('scene', 'obstacles', 2, 'radius') -> 'scene.obstacles[2].radius' (ConfigError's form; a
    key that is no plain name is quoted, as the loader does)."""
    out = ""
    for p in parts:
        out += f"[{p}]" if isinstance(p, int) and not isinstance(p, bool) else (f".{C._key_name(p)}" if out else C._key_name(p))
    return out


def in_schema(path: str) -> bool:
    """Whether ``path`` is a field (or list item) of the :class:`Config` dataclass tree."""
    tp: typing.Any = Config
    for tok in _tokens(path):
        if dataclasses.is_dataclass(tp):
            if not isinstance(tok, str):
                return False
            hints = typing.get_type_hints(tp)
            if tok not in hints:
                return False
            tp = hints[tok]
        elif typing.get_origin(tp) is tuple:
            if not isinstance(tok, int):
                return False
            args = typing.get_args(tp)
            tp = args[0] if len(args) == 2 and args[1] is Ellipsis else (args[tok] if tok < len(args) else None)
            if tp is None:
                return False
        else:
            return False
    return True


def _related(err: str, mutated: str) -> bool:
    if not mutated:  # the root itself was replaced
        return True
    if err == mutated or err.startswith((mutated + ".", mutated + "[")) or mutated.startswith((err + ".", err + "[")):
        return True  # the field itself, inside the replaced value, or the list / section holding it
    if not in_schema(err):
        return False
    sec_e, sec_m = _tokens(err)[0], _tokens(mutated)[0]
    return sec_e == sec_m or sec_m in CROSS_SECTION.get(err, set())  # a cross-field rule of the same section


def _finite_everywhere(d) -> bool:
    if isinstance(d, dict):
        return all(_finite_everywhere(v) for v in d.values())
    if isinstance(d, (list, tuple)):  # a tuple: a list setting (train.context.schedules)
        return all(_finite_everywhere(v) for v in d)
    if isinstance(d, float):
        return math.isfinite(d)
    if isinstance(d, int) and not isinstance(d, bool):
        return -(2**63) <= d < 2**63
    return isinstance(d, (str, bool))


def check_valid(cfg) -> None:
    """An accepted config: a Config, finite, and it round-trips through plain data and YAML."""
    assert isinstance(cfg, Config)
    d = config_to_dict(cfg)
    assert _finite_everywhere(d), d
    assert config_from_dict(d) == cfg
    assert config_from_dict(yaml.safe_load(yaml.safe_dump(d))) == cfg


def outcome(fn, *args, **kw):
    """Call a loader: the Config it returns (checked) or the ConfigError it raises; anything else fails."""
    try:
        cfg = fn(*args, **kw)
    except ConfigError as exc:
        assert isinstance(exc.path, str) and exc.path, exc
        assert str(exc).startswith(exc.path + ":"), str(exc)  # the message names the field first
        assert len(str(exc)) < 3000, len(str(exc))  # a readable message, whatever the value
        return exc
    check_valid(cfg)
    return cfg


# --------------------------------------------------------------------------------------------
# Strategies
# --------------------------------------------------------------------------------------------

def _huge(e: int) -> int:
    return 10**e if e > 0 else -(10 ** -e)


NASTY_NUMBERS = st.one_of(
    st.sampled_from([float("nan"), float("inf"), float("-inf"), 1e308, -1e308, 1e-320, -0.0, 0, -1, -1.0, 2**63,
                     -(2**63) - 1, 2**62, 1e16, 0.5, 3, 0.0]),
    st.sampled_from([400, -400, 309, 30]).map(_huge),  # ints beyond float / 64-bit range (mapped: short reprs in reports)
)
SCALARS = st.one_of(
    st.none(), st.booleans(), st.integers(), st.floats(), NASTY_NUMBERS, st.text(max_size=8),
    st.sampled_from(["0.5", "1e3", "nan", ".inf", "", "true", "current", "circle", "box", "polygon", "ipm", "map", "vmap", "fori"]),
)
VALUES = st.recursive(
    SCALARS,
    lambda kids: st.one_of(st.lists(kids, max_size=6), st.dictionaries(st.text(max_size=6), kids, max_size=4)),
    max_leaves=12,
)
# YAML folds the Unicode line breaks NEL, LS and PS inside a key into a space when a dumped file is
# read back (allow_unicode writes them raw), so the loader never sees such a key: not drawn
KEY_NAMES = st.one_of(
    st.text(alphabet=st.characters(blacklist_characters="\x85\u2028\u2029", blacklist_categories=("Cs",)), max_size=10),
    st.sampled_from(["camera", "robot", "lidar", "scene", "controller", "sim", "faults", "fx", "horizon", "Horizon",
                     "horizon ", "obstacles", "kind", "qp", "adp", "vicg", "random", "motion", "1", "null", "<<"]),
    st.integers(-3, 3), st.booleans(), st.none(),
)


def _children(node) -> list:
    if isinstance(node, dict):
        return sorted(node, key=repr)
    if isinstance(node, list):
        return list(range(len(node)))
    return []


def _walk(data, node, parts: tuple) -> tuple:
    """A random path into the nested data (stop anywhere below the root)."""
    while True:
        kids = _children(node)
        if not kids or (parts and data.draw(st.booleans(), label="stop here")):
            return parts
        k = data.draw(st.sampled_from(kids), label="descend")
        node = node[k]
        parts = parts + (k,)


def _get(root, parts):
    for p in parts:
        root = root[p]
    return root


def mutate(data, doc: dict) -> list[str]:
    """Apply one random mutation to ``doc`` in place; returns the dotted path it touched."""
    parts = _walk(data, doc, ())
    parent, key = _get(doc, parts[:-1]), parts[-1]
    kind = data.draw(st.sampled_from(["delete", "unknown_key", "replace", "scale", "retype", "resize", "swap_sibling"]), label="mutation")
    if kind == "delete":
        if isinstance(parent, dict):
            del parent[key]
        else:
            parent.pop(key)
            return [dotted(parts[:-1])]  # the list changes length
    elif kind == "unknown_key":
        node = _get(doc, parts)
        target, where = (node, parts) if isinstance(node, dict) else (parent, parts[:-1]) if isinstance(parent, dict) else (None, None)
        if target is None:
            parent[key] = {data.draw(KEY_NAMES, label="new key"): data.draw(VALUES, label="value")}
        else:
            k = data.draw(KEY_NAMES, label="new key")
            target[k] = data.draw(VALUES, label="value")
            return [dotted(where + (k,)) if isinstance(k, str) else dotted(where)]
    elif kind == "replace":
        parent[key] = data.draw(VALUES, label="value")
    elif kind == "scale":
        v = parent[key]
        f = data.draw(st.sampled_from([-1, 0, 1e300, -1e300, 1e-300, 2, 0.5, float("nan"), float("inf")]), label="factor")
        try:
            parent[key] = v * f if isinstance(v, (int, float)) and not isinstance(v, bool) else f
        except OverflowError:  # an earlier mutation left 10**400 there
            parent[key] = f
    elif kind == "retype":
        v = parent[key]
        parent[key] = data.draw(st.sampled_from([
            _try(str, v), [v], {"value": v}, None, _try(bool, v), _try(float, v), _try(int, v), [v] * 3,
        ]), label="retyped")
    elif kind == "resize":
        v = parent[key]
        if isinstance(v, list) and v and data.draw(st.booleans(), label="shrink"):
            v.pop(data.draw(st.integers(0, len(v) - 1), label="drop"))
        elif isinstance(v, list):
            v.append(copy.deepcopy(v[0]) if v else data.draw(SCALARS, label="item"))
        else:
            parent[key] = [v] * data.draw(st.integers(0, 9), label="length")
    elif kind == "swap_sibling":
        sibs = _children(parent)
        other = data.draw(st.sampled_from(sibs), label="sibling")
        parent[key], parent[other] = parent[other], parent[key]
        return [dotted(parts), dotted(parts[:-1] + (other,))]
    return [dotted(parts)]


def _try(f, v):
    """``f(v)``, or ``v`` itself where that conversion fails (float(10**400), int(nan), str(10**5000))."""
    try:
        return f(v)
    except (TypeError, ValueError, OverflowError):
        return v


def _assert_names_field(res, touched: list[str]) -> None:
    if isinstance(res, ConfigError):
        assert any(_related(res.path, m) for m in touched), f"{res.path!r} does not name a mutated field {touched}: {res}"


# --------------------------------------------------------------------------------------------
# Fuzz tests
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(REAL))
def test_real_configs_load_and_round_trip(name):
    cfg = load_config(ROOT / "configs" / f"{name}.yaml")
    check_valid(cfg)
    assert resolve_config(name) == cfg


@given(data=st.data(), name=st.sampled_from(sorted(REAL)), n=st.integers(1, 3))
def test_mutated_real_config_dicts(data, name, n):
    doc = copy.deepcopy(REAL[name])
    touched = []
    for _ in range(n):
        touched += mutate(data, doc)
    res = outcome(config_from_dict, doc)
    _assert_names_field(res, touched)


@given(data=st.data(), name=st.sampled_from(sorted(REAL)))
def test_mutated_real_config_files(data, name):
    """A mutated config written as YAML (sometimes with anchors: a shared sub-mapping) and loaded."""
    doc = copy.deepcopy(REAL[name])
    touched = mutate(data, doc)
    if data.draw(st.booleans(), label="alias two sections"):
        a, b = data.draw(st.sampled_from([("robot", "camera"), ("sim", "lidar"), ("scene", "controller")]), label="sections")
        doc[b] = doc.get(a)  # the same object twice: safe_dump writes &id001 / *id001
        touched += [a, b]
    p = TMP / "mutated.yaml"
    p.write_text(yaml.safe_dump(doc, allow_unicode=True))
    res = outcome(load_config, p)
    _assert_names_field(res, touched)


def test_empty_and_blank_files_are_config_errors(tmp_path):
    for text in ("", "\n", "# only a comment\n", "---\n", "~\n"):
        p = tmp_path / "c.yaml"
        p.write_text(text)
        with pytest.raises(ConfigError, match=r"^<root>: a config file must be a YAML mapping"):
            load_config(p)


@given(data=st.data(), name=st.sampled_from(["paper_sim", "hardware", "paper_b", "train_tiny", "train_paper_sim"]))
def test_truncated_or_flipped_yaml_text(data, name):
    """Truncated, byte-flipped and spliced real config files: a Config or a ConfigError."""
    raw = bytearray((ROOT / "configs" / f"{name}.yaml").read_bytes())
    kind = data.draw(st.sampled_from(["truncate", "flip", "insert", "delete_line", "non_utf8"]), label="kind")
    i = data.draw(st.integers(0, len(raw)), label="at")
    if kind == "truncate":
        blob = bytes(raw[:i])
    elif kind == "flip":
        j = min(i, len(raw) - 1)
        raw[j] ^= data.draw(st.integers(1, 255), label="xor")
        blob = bytes(raw)
    elif kind == "insert":
        ins = data.draw(st.sampled_from([b"&a ", b"*a", b"*undefined", b": ", b"- ", b"\t", b"\x00", b"!!python/object:os.system ",
                                         b"!!timestamp x ", b"!!int abc ", b"2020-13-45", b"[[[[[[", b"{", b"<<: *a\n", b"\xff\xfe"]), label="insert")
        blob = bytes(raw[:i]) + ins + bytes(raw[i:])
    elif kind == "delete_line":
        lines = bytes(raw).splitlines(keepends=True)
        k = data.draw(st.integers(0, len(lines) - 1), label="line")
        blob = b"".join(lines[:k] + lines[k + 1:])
    else:
        blob = bytes(raw[:i]) + b"\xc3\x28" + bytes(raw[i:])
    p = TMP / "text.yaml"
    p.write_bytes(blob)
    outcome(load_config, p)


@given(blob=st.binary(max_size=300))
@example(blob=b"\xff\xfe\x00c\x00a\x00m")
@example(blob=b"camera: " + b"[" * 2000)
def test_random_bytes(blob):
    p = TMP / "bytes.yaml"
    p.write_bytes(blob)
    outcome(load_config, p)


YAMLISH = st.lists(st.sampled_from([
    "camera:", "robot:", "lidar:", "scene:", "sim:", "controller:", "  fx: 400", "  fx: .nan", "  fx: 1e999", "  width: 640",
    "  radius: -1", "  - 1", "  - [1, 2]", "- ", "&a", "*a", "<<: *a", "&a {x: *a}", "!!set {a, b}", "!!binary aGk=", "? [1]",
    ": 2", "  horizon: 10", "2020-01-01", "0x1F", "0o17", "1_000", "~", "'quoted'", '"\\x00"', "---", "...", "#", "{", "}",
    "[", "]", ",", "|", ">", "  ", "\t",
]), max_size=25).map("\n".join)


@given(text=st.one_of(YAMLISH, st.text(max_size=200)))
@example(text="camera: &c {fx: *c}\n")
@example(text="a: &a [*a, *a]\nb: *a\n")
@example(text="x: !!timestamp 2001-12-14t21:59:43.10-99:00\n")
def test_random_yaml_text(text):
    p = TMP / "random.yaml"
    p.write_bytes(text.encode("utf-8"))
    outcome(load_config, p)


SECTION_KEYS = {f.name: [g.name for g in dataclasses.fields(typing.get_type_hints(Config)[f.name])] for f in dataclasses.fields(Config)}


@given(doc=st.dictionaries(
    st.one_of(st.sampled_from(sorted(SECTION_KEYS)), KEY_NAMES),
    st.one_of(VALUES, st.dictionaries(st.one_of(st.sampled_from(sorted({k for v in SECTION_KEYS.values() for k in v})), KEY_NAMES), VALUES, max_size=6)),
    max_size=7,
))
def test_random_nested_dicts(doc):
    res = outcome(config_from_dict, doc)
    if isinstance(res, ConfigError) and res.path not in ("<root>",):
        names = {C._key_name(k) for k in doc}
        in_doc = any(res.path == n or res.path.startswith((n + ".", n + "[")) for n in names)
        assert in_doc or in_schema(res.path), res  # an entry of doc, or a required field


@given(value=VALUES)
def test_non_mapping_roots(value):
    res = outcome(config_from_dict, value)
    if not isinstance(value, dict):
        assert isinstance(res, ConfigError) and res.path == "<root>"


def _schema_paths() -> list[str]:
    out = []

    def rec(d, prefix):
        for k, v in d.items():
            p = f"{prefix}.{k}" if prefix else k
            out.append(p)
            if isinstance(v, dict):
                rec(v, p)

    rec(config_to_dict(load_config(ROOT / "configs" / "paper_sim.yaml")), "")
    return out


SCHEMA_PATHS = _schema_paths()
BASE = load_config(ROOT / "configs" / "paper_sim.yaml")


@given(key=st.one_of(st.sampled_from(SCHEMA_PATHS),
                     st.tuples(st.sampled_from(SCHEMA_PATHS), st.sampled_from(["x", "0", "c", "fx", "", "kind"])).map(".".join),
                     st.text(min_size=1, max_size=20)),
       value=VALUES)
@example(key="camera.fx.foo", value=1)
@example(key="controller.name.c", value=1)  # "c" in "covg_mpc" is a substring test, not a key
@example(key="robot.pan_offset.0", value=1)
def test_replace(key, value):
    res = outcome(replace, BASE, **{key: value})
    if isinstance(res, ConfigError):
        assert _related(res.path, key) or res.path == key, res


@given(name=st.text(alphabet=st.characters(blacklist_characters="/\\", blacklist_categories=("Cs",)), max_size=20))
@example(name="paper_sim")
@example(name="")
@example(name="a\x00b")
def test_resolve_config_names(name):
    outcome(resolve_config, name)


# the training-config loader (covg_jax/train.py: base / overrides / train) builds on the same loader
TRAIN_TINY = yaml.safe_load((ROOT / "configs" / "train_tiny.yaml").read_text())
TRAIN_TINY["base"] = str(ROOT / "configs" / "paper_sim.yaml")


def train_outcome(path):
    try:
        cfg, tc, _ = train.load_train_config(path)
    except ConfigError as exc:
        assert isinstance(exc.path, str) and exc.path and str(exc).startswith(exc.path + ":"), exc
        assert len(str(exc)) < 3000
        return exc
    check_valid(cfg)
    tc.check()
    assert _finite_everywhere(dataclasses.asdict(tc))
    assert train.train_config_from_dict(dataclasses.asdict(tc)) == tc
    return cfg, tc


@given(data=st.data(), n=st.integers(1, 2))
def test_mutated_training_configs(data, n):
    doc = copy.deepcopy(TRAIN_TINY)
    touched = []
    for _ in range(n):
        touched += mutate(data, doc)
    p = TMP / "train.yaml"
    p.write_text(yaml.safe_dump(doc, allow_unicode=True))
    res = train_outcome(p)
    if isinstance(res, ConfigError) and all(m.startswith("train.") for m in touched) and res.path.startswith("train"):
        assert any(_tokens(res.path)[:2] == _tokens(m)[:2] or res.path == "train" for m in touched) or "val_seed" in res.path \
            or "collect_stride" in res.path, (res, touched)  # a cross-field rule names the other field


@given(data=st.data())
def test_truncated_or_flipped_training_yaml(data):
    raw = bytearray((ROOT / "configs" / "train_tiny.yaml").read_bytes().replace(b"base: paper_sim", f"base: {TRAIN_TINY['base']}".encode()))
    i = data.draw(st.integers(0, len(raw) - 1), label="at")
    kind = data.draw(st.sampled_from(["truncate", "flip", "insert"]), label="kind")
    if kind == "truncate":
        raw = raw[:i]
    elif kind == "flip":
        raw[i] ^= data.draw(st.integers(1, 255), label="xor")
    else:
        raw[i:i] = data.draw(st.sampled_from([b"\xff", b"[[[[", b"1: 2\n", b"  1e999", b"!!int x ", b"*a"]), label="insert")
    p = TMP / "train_text.yaml"
    p.write_bytes(bytes(raw))
    train_outcome(p)


# --------------------------------------------------------------------------------------------
# Regression tests: loader bugs the fuzzing found (each raised something other than ConfigError)
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("text, path, why", [
    (b"base: paper_sim\n\xff", "CONFIG", "not UTF-8 text"),  # was UnicodeDecodeError
    (b"base: paper_sim\noverrides: {1: 2}\n", "overrides.1", "dotted config path"),  # TypeError: keywords must be strings
    (b"base: paper_sim\ntrain: {seed: 2020-13-45}\n", "CONFIG", "month must be"),  # ValueError from PyYAML
    (b"base: paper_sim\ntrain: {critic: {lr: 1" + b"0" * 400 + b"}}\n", "train.critic.lr", "finite"),  # OverflowError
    (b"base: paper_sim\ntrain: {seed: 100000000000000000000000000}\n", "train.seed", "64-bit"),  # PRNGKey would overflow
    (b"base: paper_sim\ntrain: {critic: {lr: .inf}}\n", "train.critic.lr", "finite"),  # an infinite step was accepted
    (b"base: " + b"[" * 3000, "CONFIG", "nested too deeply"),  # RecursionError
])
def test_regression_training_config_loader(tmp_path, text, path, why):
    p = tmp_path / "t.yaml"
    p.write_bytes(text)
    with pytest.raises(ConfigError, match=why) as e:
        train.load_train_config(p)
    assert e.value.path == path


def _doc(**changes):
    d = copy.deepcopy(REAL["paper_sim"])
    for path, v in changes.items():
        sec, key = path.split("__")
        d[sec][key] = v
    return d


@pytest.mark.parametrize("value", [10**400, -(10**400), 10**5000], ids=["1e400", "-1e400", "1e5000"])
def test_regression_huge_int_for_a_float_is_a_config_error(value):
    # was OverflowError: int too large to convert to float (and ValueError from repr of 10**5000)
    with pytest.raises(ConfigError, match=r"^camera\.fx: expected a finite number") as e:
        config_from_dict(_doc(camera__fx=value))
    assert e.value.path == "camera.fx" and len(str(e.value)) < 200


def test_regression_int_beyond_64_bits_is_a_config_error():
    with pytest.raises(ConfigError, match=r"^sim\.seed: integer out of the 64-bit range"):
        config_from_dict(_doc(sim__seed=2**64))
    assert config_from_dict(_doc(sim__seed=2**63 - 1)).sim.seed == 2**63 - 1


def test_regression_non_utf8_file_is_a_config_error(tmp_path):
    # was UnicodeDecodeError
    p = tmp_path / "c.yaml"
    p.write_bytes((ROOT / "configs" / "paper_sim.yaml").read_bytes().replace(b"fx: 400.0", b"fx: 4\xff0.0"))
    with pytest.raises(ConfigError, match="not UTF-8 text"):
        load_config(p)


@pytest.mark.parametrize("text", ["camera: " + "[" * 5000 + "]" * 5000, "camera: " + "[" * 900 + "]" * 900])
def test_regression_deep_nesting_is_a_config_error(tmp_path, text):
    # was RecursionError inside PyYAML's parser
    p = tmp_path / "c.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError, match="nested too deeply"):
        load_config(p)


def test_regression_deep_value_in_a_dict_gives_a_short_message():
    deep: list = []
    for _ in range(5000):
        deep = [deep]
    with pytest.raises(ConfigError, match=r"^camera: expected a mapping") as e:  # was RecursionError from repr(value)
        config_from_dict(_doc() | {"camera": deep})
    assert len(str(e.value)) < 300


@pytest.mark.parametrize("text, why", [
    ("camera: 2020-13-45\n", "month must be in 1..12"),  # ValueError from datetime
    ("camera: !!int abc\n", "invalid literal"),  # ValueError from int()
    ("camera: !!float abc\n", "could not convert"),
    ("camera: !!timestamp x\n", "AttributeError"),  # AttributeError inside PyYAML
    ("camera: 2001-12-14t21:59:43.10-99:00\n", "offset"),  # ValueError: tz offset out of range
])
def test_regression_yaml_values_pyyaml_cannot_build_are_config_errors(tmp_path, text, why):
    p = tmp_path / "c.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=why) as e:
        load_config(p)
    assert e.value.path == "<file>"


@pytest.mark.parametrize("key", ["camera.fx.foo", "controller.name.c", "controller.name.covg", "robot.pan_offset.0", "sim.steps.x.y"])
def test_regression_replace_below_a_leaf_is_a_config_error(key):
    # was TypeError ("argument of type 'float' is not iterable", "'str' object does not support item assignment")
    with pytest.raises(ConfigError, match="unknown key") as e:
        replace(BASE, **{key: 1})
    assert e.value.path == key


def test_parse_yaml_is_the_loaders_yaml_step():
    assert C.parse_yaml("a: 1") == {"a": 1}
    with pytest.raises(ConfigError, match=r"^<file>: invalid YAML"):
        C.parse_yaml("a: [", "x.yaml")
