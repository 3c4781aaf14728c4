"""replay.load: a ride log's topics as numpy structured arrays, and the README's example."""

import json
import math
import os
import pathlib
import re
import shlex
import subprocess
import sys

import numpy as np
import pytest
from mcap.reader import make_reader

import replay
from htv_ctrl.errors import LogFormatError
from log_rewrite import rewrite
from replay import format as lf
from replay.log.arrays import schema_fields
from replay.log.reader import RideLog

ROOT = pathlib.Path(__file__).resolve().parents[2]
DATA = ROOT / "tests" / "data"
KEPT = sorted(DATA.glob("fmt*.mcap"))  # the kept logs of tests/replay/test_replay_kept_logs.py


def _leaves(obj, prefix=""):
    """(dotted path, value) of every leaf of a decoded message."""
    for key, value in obj.items():
        if isinstance(value, dict):
            yield from _leaves(value, f"{prefix}{key}.")
        else:
            yield prefix + key, value


def _same(column_value, value):
    """An array element is the decoded value (NaN for NaN, the same type)."""
    if isinstance(value, float):
        return (math.isnan(value) and math.isnan(column_value)) or column_value == value
    return type(column_value.item()) is type(value) and column_value == value


def _mcap_messages(path):
    """{topic: [(log time, decoded message)]} by the mcap package's own reader."""
    out = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            out.setdefault(channel.topic, []).append((message.log_time, lf.decode_message(message.data)))
    return out


@pytest.mark.parametrize("path", KEPT, ids=[p.name for p in KEPT])
def test_each_kept_log_loads_as_its_messages(path):
    arrays = replay.load(path)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
    assert dict((topic, len(array)) for topic, array in arrays.items()) == counts
    for topic, messages in _mcap_messages(path).items():
        array = arrays[topic]
        leaves = [dict(_leaves(message)) for _, message in messages]
        # the columns: the log time, then exactly the fields the messages have
        assert array.dtype.names[0] == "log_time_ns" and array.dtype["log_time_ns"] == np.int64
        assert set(array.dtype.names[1:]) == set().union(*leaves), topic
        assert array["log_time_ns"].tolist() == [log_time for log_time, _ in messages]
        for k, fields in enumerate(leaves):
            for name, value in fields.items():
                assert _same(array[name][k], value), (topic, k, name, array[name][k], value)


def test_the_dtypes_follow_the_schema_and_non_finite_values_stay():
    arrays = replay.load(DATA / "fmt2-regulator-inputs.mcap")
    for topic, array in arrays.items():
        kinds = dict(schema_fields(lf.CHANNEL_BY_TOPIC[topic].schema))
        for name in array.dtype.names[1:]:
            assert array.dtype[name].kind == {"number": "f", "integer": "i", "boolean": "b", "string": "U"}[
                kinds[name]], (topic, name)
    assert arrays["/htv/regulator"].dtype["pitch.kp_hat"] == np.float64
    assert arrays["/htv/events"].dtype["level"] == np.int64 and "timestamp.nsec" in arrays["/htv/events"].dtype.names
    # a first-order filter's NIS is NaN on every cycle
    nis = replay.load(DATA / "fmt2-lpf-60kg.mcap", "/htv/estimate")["/htv/estimate"]["nis"]
    assert np.isnan(nis).all()


def test_a_field_the_log_predates_is_no_column():
    older = replay.load(DATA / "fmt2-faults.mcap")
    assert "theta_ref" not in older["/htv/regulator"].dtype.names
    assert "crc" not in older["/htv/sample"].dtype.names
    assert "theta_ref" in replay.load(DATA / "fmt2-regulator-inputs.mcap")["/htv/regulator"].dtype.names


def test_only_the_topics_named_are_read_and_decoded(monkeypatch):
    path = DATA / "fmt2-faults.mcap"
    decoded = []
    decode = lf.decode_messages
    monkeypatch.setattr(lf, "decode_messages", lambda datas: decoded.append(len(datas)) or decode(datas))
    read = []
    read_channels = RideLog.read_channels
    monkeypatch.setattr(RideLog, "read_channels", lambda log, topics: read.append(list(topics))
                        or read_channels(log, topics))
    some = replay.load(path, topics=["/htv/supervisor", "/htv/estimate"])
    assert list(some) == ["/htv/estimate", "/htv/supervisor"]  # the log's channel order
    assert read == [["/htv/supervisor", "/htv/estimate"]] and sorted(decoded) == [10, 800]
    one = replay.load(path, "/htv/estimate")
    assert list(one) == ["/htv/estimate"]
    monkeypatch.undo()
    whole = replay.load(path)
    for topic in some:
        assert some[topic].dtype == whole[topic].dtype and some[topic].tobytes() == whole[topic].tobytes()
    assert one.log.path == path and one.truncated_at is None


def test_a_topic_the_log_lacks_or_a_file_that_is_no_log_is_one_line(tmp_path):
    with pytest.raises(LogFormatError, match="no channel /htv/truth"):
        replay.load(DATA / "fmt2-faults.mcap", ["/htv/truth"])
    (tmp_path / "x.mcap").write_bytes(b"not a log")
    with pytest.raises(LogFormatError, match="not an MCAP file"):
        replay.load(tmp_path / "x.mcap")


def test_a_float_some_messages_lack_is_nan_an_integer_is_an_error(tmp_path):
    source = DATA / "fmt2-kalman-85kg.mcap"

    def without(topic, field, every):
        def edit(t, seq, data):
            if t != topic or seq % every:
                return data
            message = json.loads(data)
            del message[field]
            return json.dumps(message).encode()
        return edit

    target = tmp_path / "floats.mcap"
    rewrite(source, target, message=without("/htv/estimate", "omega", 3))
    omega = replay.load(target, "/htv/estimate")["/htv/estimate"]["omega"]
    whole = replay.load(source, "/htv/estimate")["/htv/estimate"]["omega"]
    lacking = np.isnan(omega)
    assert 0 < lacking.sum() < len(omega) and np.array_equal(omega[~lacking], whole[~lacking])
    rewrite(source, target, message=without("/htv/command", "seq", 7))
    with pytest.raises(LogFormatError, match="on /htv/command lacks its integer field seq"):
        replay.load(target, "/htv/command")


def test_frame_is_the_array_as_a_data_frame():
    pandas = pytest.importorskip("pandas")
    arrays = replay.load(DATA / "fmt2-faults.mcap", ["/htv/estimate", "/htv/supervisor"])
    frame = arrays.frame("/htv/estimate")
    assert isinstance(frame, pandas.DataFrame) and list(frame.columns) == list(arrays["/htv/estimate"].dtype.names)
    assert np.array_equal(frame["theta"].to_numpy(), arrays["/htv/estimate"]["theta"])
    assert frame["log_time_ns"].dtype == np.int64
    assert list(arrays.frame("/htv/supervisor")["mode"]) == arrays["/htv/supervisor"]["mode"].tolist()


def test_frame_without_pandas_says_how_to_get_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "pandas", None)  # import pandas then raises ImportError
    with pytest.raises(ImportError, match=re.escape("pip install 'htv[pandas]'")):
        replay.load(DATA / "fmt2-faults.mcap", "/htv/estimate").frame("/htv/estimate")


def _readme_example():
    """The README's "Python API" section: its first sh block and its first python block."""
    text = (ROOT / "README.md").read_text()
    section = text.split("\n## Python API\n", 1)[1].split("\n## ", 1)[0]
    shell = re.search(r"```sh\n(.*?)```", section, re.S).group(1)
    python = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    return shell, python


def test_the_readme_example_runs(tmp_path):
    shell, python = _readme_example()
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    for line in shell.strip().splitlines():
        argv = shlex.split(line)
        assert argv[0] == "htv"
        done = subprocess.run([sys.executable, "-m", "tools.cli", *argv[1:]], cwd=tmp_path, env=env,
                              capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
    done = subprocess.run([sys.executable, "-c", python], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    cycles, mean = re.fullmatch(r"(\d+) cycles, mean pitch (\S+) rad, htv \S+\n", done.stdout).groups()
    theta = replay.load(tmp_path / "ride.mcap", "/htv/estimate")["/htv/estimate"]["theta"]
    assert int(cycles) == len(theta) > 100 and float(mean) == pytest.approx(theta.mean(), abs=1e-5)
