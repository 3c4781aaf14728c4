"""What-if replay (`htv replay --set/--filter/--out`): the side-by-side MCAP file holds the
source log untouched under /original and the replayed channels under /replayed; --set
changes exactly the key it names; bad keys and values are one line with exit status 2."""

import json

import jsonschema
import pytest
from mcap.reader import make_reader

from htv_ctrl.config import ControllerConfig
from htv_ctrl.errors import ConfigError
from replay.offline import engine, whatif
from replay import format as logformat
from replay.log.reader import RideLog

from cli_runner import htv






@pytest.fixture(scope="module")
def replayed(sim_ride_log, tmp_path_factory):
    """(output path, the --json object) of a replay with pitch.omega_n changed."""
    out = tmp_path_factory.mktemp("whatif_out") / "replayed.mcap"
    proc = htv("replay", str(sim_ride_log), "--set", "pitch.omega_n=6", "--out", str(out), "--json")
    assert proc.returncode == 0, proc.stderr
    return out, json.loads(proc.stdout)


def read_mcap(path):
    """({topic: [(log_time, sequence, data bytes)]}, {topic: schema name}, {metadata name: dict})."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        messages, schemas = {}, {}
        for schema, channel, message in reader.iter_messages():
            messages.setdefault(channel.topic, []).append((message.log_time, message.sequence, message.data))
            schemas[channel.topic] = schema.name
        metadata = {record.name: dict(record.metadata) for record in reader.iter_metadata()}
    return messages, schemas, metadata


def test_output_holds_the_original_log_unchanged_and_the_replayed_channels(sim_ride_log, replayed):
    out, _ = replayed
    messages, schemas, _ = read_mcap(out)
    source, source_schemas, _ = read_mcap(sim_ride_log)
    for topic in logformat.REQUIRED_TOPICS:
        assert messages[whatif.ORIGINAL_PREFIX + topic] == source[topic]
        assert schemas[whatif.ORIGINAL_PREFIX + topic] == source_schemas[topic]
    for topic in whatif.REPLAYED_TOPICS:
        assert schemas[whatif.REPLAYED_PREFIX + topic] == source_schemas[topic]
        schema = logformat.CHANNEL_BY_TOPIC[topic].schema
        for _, _, data in messages[whatif.REPLAYED_PREFIX + topic][:50]:
            jsonschema.validate(json.loads(data), schema)
    assert not [t for t in messages if not t.startswith((whatif.ORIGINAL_PREFIX + "/", whatif.REPLAYED_PREFIX + "/"))]
    cycles = len(source[logformat.TOPIC_SAMPLE])
    replayed_commands = messages[whatif.REPLAYED_PREFIX + logformat.TOPIC_COMMAND]
    assert len(replayed_commands) == cycles
    assert [t for t, _, _ in replayed_commands] == [t for t, _, _ in source[logformat.TOPIC_COMMAND]]


def test_replayed_commands_differ_where_the_changed_gain_acts(sim_ride_log, replayed):
    out, summary = replayed
    messages, _, _ = read_mcap(out)
    logged = [logformat.decode_message(d) for _, _, d in messages[whatif.ORIGINAL_PREFIX + logformat.TOPIC_COMMAND]]
    again = [logformat.decode_message(d) for _, _, d in messages[whatif.REPLAYED_PREFIX + logformat.TOPIC_COMMAND]]
    assert logged[0]["c_theta"] != again[0]["c_theta"]  # the pitch law acts from the first cycle
    assert logged[0]["c_delta"] == again[0]["c_delta"]  # the yaw law is not touched by pitch.omega_n
    biggest = max(abs(a["c_theta"] - b["c_theta"]) for a, b in zip(logged, again))
    assert summary["max_abs_diff"]["c_theta"] == biggest
    assert list(summary["changed"]) == ["pitch.omega_n"] and summary["changed"]["pitch.omega_n"][1] == 6.0
    assert summary["mode_changes"]["original"][0]["cycle"] == 0


def test_set_changes_exactly_the_named_key_in_the_output_metadata(replayed):
    out, _ = replayed
    _, _, metadata = read_mcap(out)
    original = ControllerConfig.from_dict(json.loads(metadata[whatif.META_ORIGINAL_CONFIG]["json"]))
    changed = ControllerConfig.from_dict(json.loads(metadata[whatif.META_REPLAYED_CONFIG]["json"]))
    differences = whatif.config_differences(original, changed)
    assert list(differences) == ["pitch.omega_n"]
    assert differences["pitch.omega_n"][1] == 6.0
    assert ControllerConfig.from_toml(metadata[whatif.META_REPLAYED_CONFIG]["toml"]) == changed
    assert json.loads(metadata[whatif.META_WHATIF]["settings"]) == ["pitch.omega_n=6"]
    assert logformat.META_CONFIG not in metadata


def test_replaying_the_logged_configuration_writes_the_logged_outputs(sim_ride_log, tmp_path):
    """No --set: the /replayed channels equal the /original ones (the replay is exact)."""
    out = tmp_path / "same.mcap"
    proc = htv("replay", str(sim_ride_log), "--out", str(out), "--json")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["changed"] == {} and summary["same_modes"]
    assert set(summary["max_abs_diff"].values()) == {0.0}
    messages, _, _ = read_mcap(out)
    for topic in (logformat.TOPIC_COMMAND, logformat.TOPIC_ESTIMATE, logformat.TOPIC_REGULATOR,
                  logformat.TOPIC_SUPERVISOR):
        original = [logformat.decode_message(d) for _, _, d in messages[whatif.ORIGINAL_PREFIX + topic]]
        again = [logformat.decode_message(d) for _, _, d in messages[whatif.REPLAYED_PREFIX + topic]]
        assert again == original, topic


def test_filter_switch_and_check_with_set_report_mismatches(sim_ride_log):
    ride = engine.load_ride(RideLog.open(sim_ride_log))
    config = whatif.whatif_config(ride.config, ["yaw.gamma=3"], "lpf")
    assert list(whatif.config_differences(ride.config, config)) == ["filter.kind", "yaw.gamma"]
    proc = htv("replay", str(sim_ride_log), "--check", "--set", "yaw.gamma=3", "--json")
    assert proc.returncode == 1, proc.stderr
    report = json.loads(proc.stdout)
    assert report["mismatches"] > 0 and report["first_mismatch"] is not None
    assert list(report["whatif"]["changed"]) == ["yaw.gamma"]
    assert htv("replay", str(sim_ride_log), "--check").returncode == 0


@pytest.mark.parametrize("options, named", [
    (["--set", "pitch.no_such_key=6"], "pitch.no_such_key"),
    (["--set", "pitch.omega_n=-6"], "pitch.omega_n"),
    (["--set", "pitch.omega_n"], "KEY=VALUE"),
    (["--filter", "median"], "filter.kind"),
])
def test_bad_settings_are_one_line_and_exit_2(sim_ride_log, tmp_path, options, named):
    out = tmp_path / "never.mcap"
    proc = htv("replay", str(sim_ride_log), *options, "--out", str(out))
    assert proc.returncode == 2
    assert proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and named in lines[0] and "Traceback" not in proc.stderr
    assert not out.exists()


def test_existing_output_is_refused_without_force(sim_ride_log, replayed):
    out, _ = replayed
    proc = htv("replay", str(sim_ride_log), "--out", str(out))
    assert proc.returncode == 2 and "already exists" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    with pytest.raises(ConfigError, match="is the ride log being replayed"):
        log = RideLog.open(sim_ride_log)
        ride = engine.load_ride(log)
        whatif.write_whatif(log, ride, engine.replay(ride), ride.config, sim_ride_log, [], force=True)


def test_an_open_loop_what_if_sees_the_vehicle_move_as_logged(sim_ride_log):
    """A changed pitch gain changes the commands, not what the tilt sensor is compensated
    with: the pitch estimate is the logged one bit for bit, and the vehicle stays up."""
    ride = engine.load_ride(RideLog.open(sim_ride_log))
    config = whatif.whatif_config(ride.config, ["pitch.omega_n=6"])
    result = engine.replay(ride, config)
    assert ride.config.filter.accel_compensation
    assert result.values["estimate.theta"] == ride.values["estimate.theta"]
    assert result.values["c_theta"] != ride.values["c_theta"]
    assert "FALLEN" not in result.modes


def test_output_holds_each_schema_once(sim_ride_log, replayed):
    out, _ = replayed
    with open(out, "rb") as f:
        schemas = make_reader(f).get_summary().schemas.values()
    keys = [(s.name, s.encoding, s.data) for s in schemas]
    assert len(keys) == len(set(keys)) == len(RideLog.open(sim_ride_log).channels)  # /replayed shares /original's


def test_inspect_summarises_a_whatif_output(sim_ride_log, replayed):
    out, _ = replayed
    proc = htv("inspect", str(out), "--json")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    messages, _, _ = read_mcap(out)
    assert summary["kind"] == "what-if" and summary["source"] == str(sim_ride_log)
    assert summary["channels"] == {topic: len(m) for topic, m in messages.items()}
    assert summary["cycles"] == len(messages[whatif.ORIGINAL_PREFIX + logformat.TOPIC_SAMPLE])
    assert list(summary["changed"]) == ["pitch.omega_n"] and summary["settings"] == ["pitch.omega_n=6"]
    text = htv("inspect", str(out))
    assert text.returncode == 0 and "what-if output of" in text.stdout and "pitch.omega_n" in text.stdout
