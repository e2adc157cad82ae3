"""ROS 2 bags (covg_jax/bag.py, docs/bags.md): a simulated episode written by rosbags opens with the
mcap library's and rosbags' readers; its replay through OnlineController reproduces the episode's
commands (float64); bad bags give one-line errors; cut or damaged files never raise anything else."""

import functools
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from covg_jax import bag, cli, export
from covg_jax.deploy import replay
from covg_jax.control import controller as ctl
from covg_jax.model import kinematics as kin
from covg_jax.sim import episode as sim
from covg_jax.config import resolve_config
from covg_jax.model.scene import scene_from_config

CFG = resolve_config("paper_sim")
STEPS = 60


@functools.lru_cache(maxsize=1)
def _episode():
    jax.config.update("jax_enable_x64", True)
    params = ctl.init_params(CFG, jnp.float64)
    scene = scene_from_config(CFG, jnp.float64)
    key = jax.random.PRNGKey(3)
    traj, _ = sim.rollout(CFG, params, scene, key, STEPS)
    obs = sim.episode_observations(CFG, scene, key, traj)
    return params, scene, traj, obs


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    params, scene, traj, obs = _episode()
    root = tmp_path_factory.mktemp("bags")
    counts = bag.write_episode_bag(root / "episode", CFG, scene, traj, obs)
    export.write_bundle(root / "bundle", CFG, params, dtype="float64", with_function=False)
    return root, counts, traj


@pytest.fixture(scope="module")
def controller(recorded):
    return export.OnlineController.load(recorded[0] / "bundle")


def _mcap(path):
    return next(path.glob("*.mcap"))


def test_recorded_bag_opens_with_the_mcap_and_rosbags_readers(recorded):
    from mcap.reader import make_reader
    from rosbags.rosbag2 import Reader

    root, counts, _ = recorded
    every = int(round(bag.MARKER_PERIOD_S / CFG.sim.dt))
    expected = {t: STEPS for r, t in bag.TOPICS.items() if r != "obstacles"} | {bag.TOPICS["obstacles"]: -(-STEPS // every)}
    assert counts == expected
    with open(_mcap(root / "episode"), "rb") as fh:
        seen: dict = {}
        schemas = {}
        for schema, channel, _msg in make_reader(fh).iter_messages():
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
            schemas[channel.topic] = schema.name
    assert seen == expected
    assert schemas == {t: bag.TYPES[r] for r, t in bag.TOPICS.items()}
    with Reader(root / "episode") as r:
        assert {c.topic: c.msgcount for c in r.connections} == expected
        assert {c.topic: c.msgtype for c in r.connections} == schemas
        conn = [c for c in r.connections if c.topic == "/scan"]
        _, t, raw = next(r.messages(connections=conn))
        scan = bag.typestore().deserialize_cdr(raw, "sensor_msgs/msg/LaserScan")
        assert t == 0 and len(scan.ranges) == CFG.lidar.num_beams
    info = bag.bag_info(root / "episode")
    assert info["messages"] == sum(expected.values())


def test_replay_reproduces_the_recorded_commands(recorded, controller, tmp_path):
    root, _, traj = recorded
    data = bag.read_bag(root / "episode")
    assert data.truncated is None
    np.testing.assert_allclose(data.custom["s_star"], np.asarray(_episode()[1].s_star))
    res = replay.replay(data, controller)
    assert len(res.t_s) == STEPS
    ok = np.asarray([lv == "ok" for lv in res.level])
    assert ok.sum() >= STEPS - 2, res.reasons
    np.testing.assert_array_equal(res.u_recorded, np.asarray(traj.u))
    assert np.max(np.abs(res.u - np.asarray(traj.u))[ok]) <= 1e-6
    assert np.max(np.abs(np.asarray(traj.u))) > 1e-2  # the episode moves
    summary = replay.write_replay(tmp_path / "out", data, res, controller)
    assert summary["max_abs_u_diff_vs_bag_ok_ticks"] <= 1e-6
    for f in ("commands.csv", "replay.json", "error.png", "commands.png"):
        assert (tmp_path / "out" / f).exists()
    assert {k: v["messages"] for k, v in bag.bag_info(tmp_path / "out" / "commands_bag")["topics"].items()} == {
        "/cmd_vel": STEPS, "/gimbal/rate_cmd": STEPS, "/covg/status": STEPS}
    rows = (tmp_path / "out" / "commands.csv").read_text().splitlines()
    assert len(rows) == STEPS + 1 and rows[0].startswith("t_s,v,omega")


def _rewrite(src, dest, edit):
    """Copy bag ``src`` to ``dest`` message by message with rosbags; ``edit(topic, i, t)`` returns
    ``(topic, t)`` to write or None to drop the message (``i`` counts per topic)."""
    from rosbags.rosbag2 import Reader, StoragePlugin, Writer

    seen: dict = {}
    with Reader(src) as r, Writer(dest, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns: dict = {}
        for c, t, raw in r.messages():
            i = seen[c.topic] = seen.get(c.topic, -1) + 1
            e = edit(c.topic, i, t)
            if e is None:
                continue
            topic, t2 = e
            if topic not in conns:
                conns[topic] = w.add_connection(topic, c.msgtype, typestore=bag.typestore())
            w.write(conns[topic], t2, raw)
    return dest


def _error(path, capsys):
    with pytest.raises(bag.BagError) as e:
        bag.read_bag(path)
    msg = str(e.value)
    assert "\n" not in msg
    assert cli.main(["replay", str(path), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "Traceback" not in err and str(path) in err
    return msg


def test_a_stamp_beyond_int64_ends_the_read_there(recorded, tmp_path):
    """... or past int64 nanoseconds (MCAP stores u64): the read stops at that message, as at a cut."""
    src = recorded[0] / "episode"
    big = _rewrite(src, tmp_path / "big", lambda tp, i, t: (tp, 2**63 + 7 if tp == "/odom" and i == STEPS - 1 else t))
    got = bag.read_bag(big)
    assert "beyond int64" in got.truncated and len(got.series["odom"].t_ns) == STEPS - 1


def test_bad_bags_give_one_line_errors(recorded, tmp_path, capsys):
    src = recorded[0] / "episode"
    missing = _rewrite(src, tmp_path / "missing", lambda tp, i, t: None if tp == "/scan" else (tp, t))
    assert "no topic /scan" in _error(missing, capsys)
    wrong = _rewrite(src, tmp_path / "wrong", lambda tp, i, t: None if tp == "/scan" else ("/scan" if tp == "/covg/status" else tp, t))
    assert "/scan has type diagnostic_msgs/msg/DiagnosticStatus, expected sensor_msgs/msg/LaserScan" in _error(wrong, capsys)
    dup = _rewrite(src, tmp_path / "dup", lambda tp, i, t: (tp, t - 50_000_000 if tp == "/odom" and i == 7 else t))
    assert "/odom: duplicate stamps at message 7" in _error(dup, capsys)
    uns = _rewrite(src, tmp_path / "unsorted", lambda tp, i, t: (tp, t - 120_000_000 if tp == "/odom" and i == 9 else t))
    assert "/odom: unsorted stamps at message 9" in _error(uns, capsys)
    # a flipped high byte of a stamp: a gap of years (replay would tick through all of it) ...
    gap = _rewrite(src, tmp_path / "gap", lambda tp, i, t: (tp, t + 10**17 if tp == "/odom" and i == STEPS - 1 else t))
    assert f"/odom: a gap of 1e+08 s before message {STEPS - 1}" in _error(gap, capsys)
    quiet = _rewrite(src, tmp_path / "quiet", lambda tp, i, t: (tp, t + 10**13 if tp == "/covg/status" and i == STEPS - 1 else t))
    assert bag.read_bag(quiet).truncated is None  # an output topic silent for 2.8 h is not damage
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "no .mcap file" in _error(empty, capsys)
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    assert "not" in _error(tmp_path / "junk.mcap", capsys)
    assert "no such file" in _error(tmp_path / "nowhere", capsys)
    with pytest.raises(bag.BagError, match="--topic"):
        bag.parse_topics(["camera=/x"])


def test_a_cut_bag_replays_up_to_the_cut(recorded, controller, tmp_path):
    src = recorded[0] / "episode"
    cut = tmp_path / "cut"
    shutil.copytree(src, cut)
    f = _mcap(cut)
    data = f.read_bytes()
    f.write_bytes(data[: len(data) * 2 // 3])
    d = bag.read_bag(cut)
    assert d.truncated is not None
    n = len(d.series["features"].t_ns)
    assert 0 < n < STEPS
    res = replay.replay(d, controller)
    full = replay.replay(bag.read_bag(src), controller)
    k = len(res.t_s)
    assert 0 < k <= STEPS
    np.testing.assert_allclose(res.u[: n - 1], full.u[: n - 1], atol=1e-12)  # the same commands before the cut


@settings(deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])  # examples: the profile (conftest.py)
@given(data=st.data())
def test_fuzzed_bags_never_fail_other_than_with_a_bag_error(recorded, controller, tmp_path_factory, data):
    """Cut at any byte, or bytes overwritten anywhere: either a BagError with one line, or a bag
    that replays (up to its cut) to finite commands."""
    src = recorded[0] / "episode"
    blob = _mcap(src).read_bytes()
    mode = data.draw(st.sampled_from(["cut", "corrupt", "both"]))
    b = bytearray(blob)
    if mode in ("corrupt", "both"):
        for _ in range(data.draw(st.integers(1, 8))):
            at = data.draw(st.integers(0, len(b) - 1))
            b[at] = data.draw(st.integers(0, 255))
    if mode in ("cut", "both"):
        b = b[: data.draw(st.integers(0, len(b)))]
    d = tmp_path_factory.mktemp("fuzz")
    shutil.copy(src / "metadata.yaml", d / "metadata.yaml")
    (d / _mcap(src).name).write_bytes(bytes(b))
    try:
        got = bag.read_bag(d)
    except bag.BagError as e:
        assert "\n" not in str(e) and str(d) in str(e)
        return
    res = replay.replay(got, controller)
    assert np.all(np.isfinite(res.u))
    lim = kin.Limits.from_config(CFG.robot, jnp.float64)
    assert np.all(res.u <= np.asarray(lim.u_max) + 1e-9) and np.all(res.u >= np.asarray(lim.u_min) - 1e-9)


# slow tier (the CI run's 20-minute rule, ~40 s): the fast suite records a bag and reads it with both readers
@pytest.mark.slow
def test_covg_run_bag_writes_a_readable_bag(tmp_path, capsys):
    """The README's record command: `covg run CONFIG --bag DIR` (float32 here)."""
    dest = tmp_path / "run_bag"
    assert cli.main(["run", "paper_sim", "--steps", "20", "--out", str(tmp_path / "run"), "--bag", str(dest)]) == 0
    assert sorted(p.name for p in dest.iterdir()) == ["metadata.yaml", "run_bag.mcap"]
    info = bag.bag_info(dest)
    assert info["topics"]["/scan"]["messages"] == 20 and info["topics"]["/covg/features"]["type"] == bag.TYPES["features"]
    from mcap.reader import make_reader

    with open(dest / "run_bag.mcap", "rb") as fh:  # the format's own reader, through the summary section
        summary = make_reader(fh).get_summary()
        per_topic = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
    assert per_topic == {k: v["messages"] for k, v in info["topics"].items()}
    d = bag.read_bag(dest)
    assert d.custom["seed"] == 0 and d.custom["controller"] == CFG.controller.name
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no partial folder left


# slow (a sweep compile, ~40 s): the same writer as `covg run --bag` above, called per episode
@pytest.mark.slow
def test_sweep_bag_episodes(tmp_path):
    out = tmp_path / "sweep"
    assert cli.main(["sweep", "paper_sim", "--scenes", "3", "--steps", "20", "--out", str(out), "--bag-episodes", "2",
                     "--plot-episodes", "0", "--no-progress"]) == 0
    bags = sorted(p.name for p in (out / "bags").iterdir())
    assert bags == ["episode_000", "episode_001"]
    for b in bags:
        d = bag.read_bag(out / "bags" / b)
        assert len(d.series["features"].t_ns) <= 20 and d.custom["scene_index"] == int(b[-3:])
