"""Scenario files: reading, checking, writing, and running them from the CLI.

A built-in scenario shown as a file runs to the same results bit for bit;
every bad file is one line (exit 2) naming the file and the key; every
example file, in ``examples/scenarios`` and in ``docs/scenarios.md``, runs.
"""

import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_csv
from helpers import usage_error

from cosim.cli.main import main
from cosim.models.driver import MANOEUVRE_RAMP, MANOEUVRE_SINE, MANOEUVRE_SINE_DWELL, MANOEUVRE_STEP, MANOEUVRE_TABLE
from cosim.scenarios.runner import DEFAULT_RECORD, SCENARIOS
from cosim.scenarios.scenario_file import DEFAULT_KINDS, LOAD_INSTANCES, ScenarioFileError, dumps, load, loads

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples" / "scenarios"

MINIMAL = """
stop_time = 0.05
step = 1e-4
speed = 0.0

[manoeuvre]
kind = "sine"
angle_unit = "deg"
amplitude = 90
frequency = 0.5
"""


def write(tmp_path, text, name="s.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def run_cli(capsys, argv):
    status = main(argv)
    out, err = capsys.readouterr()
    assert status == 0, err
    return out


# --- the built-ins as files -----------------------------------------------------------------------------

def test_scenarios_lists_every_builtin(capsys):
    printed = run_cli(capsys, ["scenarios"])
    for name, scenario in SCENARIOS.items():
        assert any(line.startswith(name) and scenario.description in line for line in printed.splitlines())


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_shown_builtin_reads_back_to_the_same_settings(capsys, name):
    text = run_cli(capsys, ["scenarios", "--show", name])
    found = loads(text)
    builtin = SCENARIOS[name]
    assert (found.scenario.name, found.scenario.stop_time, found.scenario.step, found.scenario.v_car) == \
        (builtin.name, builtin.stop_time, builtin.step, builtin.v_car)
    assert found.scenario.record == DEFAULT_RECORD and found.scenario.load == builtin.load
    assert found.kinds == {instance: DEFAULT_KINDS[instance] for instance in LOAD_INSTANCES[builtin.load]}
    assert found.algorithm == "gauss-seidel" and found.output_interval is None
    # the same parameters, the manoeuvre now said explicitly (a sine), the angles exactly
    expected = {instance: dict(values) for instance, values in builtin.parameters.items()}
    expected["driver"]["manoeuvre"] = MANOEUVRE_SINE
    assert found.scenario.parameters == expected
    assert 'angle_unit = "deg"' in text  # 120 and 60 deg convert back exactly


def test_shown_parking_runs_unchanged_to_identical_results(capsys, tmp_path, fmu_paths):
    shown = write(tmp_path, run_cli(capsys, ["scenarios", "--show", "parking"]), "parking.toml")
    fmus = [option for instance in ("plant", "controller") for option in ("--fmu", f"{instance}={fmu_paths[instance]}")]
    builtin = json.loads(run_cli(capsys, ["run", "parking", "--out", str(tmp_path / "a"), "--quiet", "--json",
                                          *fmus]))
    from_file = json.loads(run_cli(capsys, ["run", "--scenario-file", str(shown), "--out", str(tmp_path / "b"),
                                            "--quiet", "--json", *fmus]))
    a, b = read_csv(str(tmp_path / "a" / "result.csv")), read_csv(str(tmp_path / "b" / "result.csv"))
    assert a.dtype == b.dtype and len(a) == 40001
    assert (a == b).all()
    assert (tmp_path / "a" / "result.csv").read_bytes() == (tmp_path / "b" / "result.csv").read_bytes()
    for key in ("wall_time_s", "result_csv", "result_file", "plot"):
        builtin.pop(key), from_file.pop(key)
    assert builtin == from_file


def test_shown_driving_runs_to_identical_results_with_cores(capsys, tmp_path):
    shown = write(tmp_path, run_cli(capsys, ["scenarios", "--show", "driving"]).replace('"pythonfmu"', '"core"'))
    run_cli(capsys, ["run", "driving", "--cores", "--stop-time", "0.5", "--out", str(tmp_path / "a"), "--quiet"])
    run_cli(capsys, ["run", "--scenario-file", str(shown), "--stop-time", "0.5", "--out", str(tmp_path / "b"),
                     "--quiet"])
    assert (tmp_path / "a" / "result.csv").read_bytes() == (tmp_path / "b" / "result.csv").read_bytes()


def test_shown_driving_vehicle_runs_to_identical_results_with_cores(capsys, tmp_path):
    shown = write(tmp_path, run_cli(capsys, ["scenarios", "--show", "driving-vehicle"]).replace('"pythonfmu"', '"core"'))
    assert 'load = "vehicle"' in shown.read_text() and "[instances.vehicle]" in shown.read_text()
    run_cli(capsys, ["run", "driving-vehicle", "--cores", "--stop-time", "0.2", "--out", str(tmp_path / "a"),
                     "--quiet"])
    run_cli(capsys, ["run", "--scenario-file", str(shown), "--stop-time", "0.2", "--out", str(tmp_path / "b"),
                     "--quiet"])
    header = (tmp_path / "b" / "result.csv").read_text().splitlines()[0]
    assert "vehicle.yaw_rate" in header and "tire." not in header
    assert (tmp_path / "a" / "result.csv").read_bytes() == (tmp_path / "b" / "result.csv").read_bytes()


def test_tire_instance_is_refused_with_a_vehicle_load(capsys, tmp_path):
    text = MINIMAL.replace("[manoeuvre]", 'load = "vehicle"\n\n[manoeuvre]', 1)
    path = write(tmp_path, text + '\n[instances.tire]\nkind = "core"\n')
    line = usage_error(capsys, ["run", "--scenario-file", str(path)])
    assert "instances.tire: unknown instance; instances: plant, controller, vehicle, driver" in line


def test_native_kind_runs_the_native_fmus_with_the_same_results(capsys, tmp_path):
    text = run_cli(capsys, ["scenarios", "--show", "parking"])
    pythonfmu = write(tmp_path, text, "pythonfmu.toml")
    native = write(tmp_path, text.replace('kind = "pythonfmu"', 'kind = "native"'), "native.toml")
    assert 'kind = "native"' in native.read_text()
    for path, out in ((pythonfmu, "a"), (native, "b")):
        run_cli(capsys, ["run", "--scenario-file", str(path), "--stop-time", "0.2", "--out", str(tmp_path / out),
                         "--quiet", "--no-plot"])
    assert (tmp_path / "a" / "result.csv").read_bytes() == (tmp_path / "b" / "result.csv").read_bytes()
    assert loads(native.read_text()).kinds["plant"] == "native"


# --- what a file sets --------------------------------------------------------------------------------------

def test_degrees_and_radians_give_the_same_driver_parameters():
    deg = loads(MINIMAL)
    rad = loads(MINIMAL.replace('"deg"', '"rad"').replace("amplitude = 90", f"amplitude = {math.pi / 2!r}"))
    assert deg.scenario.parameters["driver"] == rad.scenario.parameters["driver"] == {
        "manoeuvre": MANOEUVRE_SINE, "amplitude": math.radians(90), "frequency": 0.5}


@pytest.mark.parametrize("table, expected", [
    ('kind = "step"\nangle_unit = "deg"\namplitude = 45\nrise_time = 0.1\nstart = 0.5\noffset = -10',
     {"manoeuvre": MANOEUVRE_STEP, "amplitude": math.radians(45), "rise_time": 0.1, "t_start": 0.5,
      "offset": math.radians(-10)}),
    ('kind = "ramp"\nangle_unit = "deg"\nrate = 20\nstart = 1', {"manoeuvre": MANOEUVRE_RAMP,
                                                                  "rate": math.radians(20), "t_start": 1.0,
                                                                  "amplitude": 0.0}),
    ('kind = "ramp"\nangle_unit = "rad"\nrate = -0.5\namplitude = -1.0', {"manoeuvre": MANOEUVRE_RAMP, "rate": -0.5,
                                                                          "amplitude": -1.0}),
    ('kind = "sine-with-dwell"\nangle_unit = "deg"\namplitude = 180\nfrequency = 0.7\ndwell_time = 0.5',
     {"manoeuvre": MANOEUVRE_SINE_DWELL, "amplitude": math.radians(180), "frequency": 0.7, "dwell_time": 0.5}),
    ('kind = "table"\nangle_unit = "deg"\npoints = [[0, 0], [1, 30], [2.5, -30]]',
     {"manoeuvre": MANOEUVRE_TABLE,
      "angle_table": f"0.0,0.0; 1.0,{math.radians(30)!r}; 2.5,{math.radians(-30)!r}"}),
])
def test_each_manoeuvre_sets_the_driver(table, expected):
    text = MINIMAL[:MINIMAL.index("[manoeuvre]")] + "[manoeuvre]\n" + table + "\n"
    assert loads(text).scenario.parameters["driver"] == expected


@pytest.mark.parametrize("csv_text, unit_key, in_degrees", [
    ("time,angle_deg\n0,0\n0.5,10\n1.5,-20\n", "", True),
    ("time_s,angle_rad\n0,0\n0.5,0.1\n1.5,-0.2\n", "", False),
    ("time,angle\n0,0\n0.5,10\n1.5,-20\n", 'angle_unit = "deg"\n', True),
    ("time,angle\n0,0\n0.5,0.1\n1.5,-0.2\n", 'angle_unit = "rad"\n', False),
    ("speed,Time,ANGLE_DEG,note\n3,0,0,a\n\n3,0.5,10,b\n3,1.5,-20,c\n", "", True),  # other columns, a blank row
])
def test_table_from_a_csv_file(tmp_path, csv_text, unit_key, in_degrees):
    (tmp_path / "profile.csv").write_text(csv_text)
    text = MINIMAL[:MINIMAL.index("[manoeuvre]")] + f'[manoeuvre]\nkind = "table"\n{unit_key}file = "profile.csv"\n'
    found = load(write(tmp_path, text))
    angles = [math.radians(a) for a in (0.0, 10.0, -20.0)] if in_degrees else [0.0, 0.1, -0.2]
    assert found.scenario.parameters["driver"] == {
        "manoeuvre": MANOEUVRE_TABLE,
        "angle_table": "; ".join(f"{t!r},{a!r}" for t, a in zip((0.0, 0.5, 1.5), angles))}


def test_instances_kinds_paths_parameters_and_outputs(tmp_path, fmu_paths):
    copy = tmp_path / "fmus" / "my plant.fmu"
    copy.parent.mkdir()
    shutil.copy(fmu_paths["plant"], copy)
    text = MINIMAL.replace("speed = 0.0", 'speed = 0.0\nalgorithm = "jacobi"') + """
[instances.plant]
path = "fmus/my plant.fmu"
parameters = { J1 = 0.05 }
[instances.controller]
kind = "core"
[instances.controller.parameters]
n_sections = 1
p_1 = 900.0
z_1 = 60
[instances.driver]
kind = "pythonfmu"
parameters = { Kp = 25.0 }
[outputs]
record = ["plant.tau_s", "driver.theta_ref"]
interval = 1e-3
"""
    found = load(write(tmp_path, text))
    assert found.kinds == {"plant": "fmu", "controller": "core", "tire": "core", "driver": "pythonfmu"}
    assert found.fmu_paths == {"plant": copy} and found.fmus == ("driver", "plant")
    assert found.scenario.parameters["plant"] == {"J1": 0.05}
    assert found.scenario.parameters["controller"] == {"n_sections": 1, "p_1": 900.0, "z_1": 60.0}
    assert found.scenario.parameters["driver"]["Kp"] == 25.0
    assert found.scenario.record == ("plant.tau_s", "driver.theta_ref")
    assert found.algorithm == "jacobi" and found.output_interval == 1e-3


def test_file_runs_with_its_settings_and_options_override_them(capsys, tmp_path, fmu_paths):
    text = MINIMAL + """
[instances.plant]
kind = "core"
[instances.controller]
kind = "core"
[outputs]
record = ["plant.tau_s", "driver.theta_ref"]
interval = 1e-3
"""
    path = write(tmp_path, text)
    summary = json.loads(run_cli(capsys, ["run", "--scenario-file", str(path), "--out", str(tmp_path / "o"),
                                          "--quiet", "--json"]))
    assert summary["scenario"] == "s" and summary["steps"] == 500 and summary["algorithm"] == "gauss-seidel"
    data = read_csv(str(tmp_path / "o" / "result.csv"))
    assert data.dtype.names == ("time", "plant.tau_s", "driver.theta_ref") and len(data) == 51
    assert data["driver.theta_ref"][-1] == pytest.approx(math.radians(90) * math.sin(math.pi * 0.05), rel=1e-12)
    summary = json.loads(run_cli(capsys, ["run", "--scenario-file", str(path), "--out", str(tmp_path / "p"),
                                          "--quiet", "--json", "--stop-time", "0.02", "--algorithm", "jacobi",
                                          "--output-interval", "1e-4", "--param", "driver.Kp=30",
                                          "--fmu", f"plant={fmu_paths['plant']}"]))
    assert summary["steps"] == 200 and summary["algorithm"] == "jacobi"
    assert len(read_csv(str(tmp_path / "p" / "result.csv"))) == 201


def test_check_says_ok_without_running(capsys, tmp_path):
    path = write(tmp_path, MINIMAL)
    printed = run_cli(capsys, ["scenarios", "--check", str(path)])
    assert printed.startswith(f"{path}: ok: scenario s, 0.05 s at 0.0001 s")
    assert not (tmp_path / "out").exists()


# --- bad files -----------------------------------------------------------------------------------------------

def _with(**changes):
    """MINIMAL with lines replaced (key -> new line, or None to drop it), or text appended under '+'."""
    lines = MINIMAL.strip().splitlines()
    for key, line in changes.items():
        if key == "plus":
            continue
        index = next(i for i, text in enumerate(lines) if text.split(" = ")[0] == key)
        if line is None:
            del lines[index]
        else:
            lines[index] = line
    return "\n".join(lines) + "\n" + changes.get("plus", "")


BAD_FILES = [
    (_with(plus="stop_tim = 3\n"), ["manoeuvre.stop_tim: unknown key"]),
    ("stop_tim = 3\n" + MINIMAL, ["stop_tim: unknown key; a scenario file takes: name, description, stop_time"]),
    (_with(stop_time=None), ["stop_time: missing; it is required"]),
    (_with(stop_time='stop_time = "4 s"'), ["stop_time: is the string '4 s'; give a number (s)"]),
    (_with(stop_time="stop_time = true"), ["stop_time: is the boolean true; give a number (s)"]),
    (_with(step="step = -1e-4"), ["step: -0.0001 must be > 0 (s)"]),
    (_with(step="step = 0"), ["step: 0.0 must be > 0 (s)"]),
    (_with(speed="speed = inf"), ["speed: inf is not finite"]),
    (_with(speed="speed = [1]"), ["speed: is an array; give a number (m/s)"]),
    ('algorithm = "euler"\n' + MINIMAL, ["algorithm: 'euler' is not one of 'gauss-seidel', 'jacobi'"]),
    (MINIMAL[:MINIMAL.index("[manoeuvre]")], ["manoeuvre: missing; it is required"]),
    ('manoeuvre = "sine"\n' + MINIMAL[:MINIMAL.index("[manoeuvre]")], ["manoeuvre: is the string 'sine'; give a table"]),
    (_with(kind='kind = "slalom"'), ["manoeuvre.kind: 'slalom' is not one of 'sine', 'step', 'ramp'"]),
    (_with(kind=None), ["manoeuvre.kind: missing"]),
    (_with(angle_unit=None), ["manoeuvre.angle_unit: missing; manoeuvre.amplitude is an angle"]),
    (_with(angle_unit='angle_unit = "grad"'), ["manoeuvre.angle_unit: 'grad' is not one of 'deg', 'rad'"]),
    (_with(amplitude="amplitude = 1000"), ["manoeuvre.amplitude: 1000.0 deg is out of range: must be >= -720 deg "
                                           "and <= 720 deg"]),
    (_with(amplitude="amplitude = 1e308"), ["manoeuvre.amplitude: 1e+308 deg is out of range"]),
    (_with(frequency="frequency = 1e308"), ["manoeuvre.frequency: 1e+308 Hz is out of range: must be >= 0 Hz "
                                            "and <= 100 Hz"]),
    (_with(frequency=None), ["manoeuvre.frequency: missing"]),
    (_with(plus="rise_time = 0.1\n"), ["manoeuvre.rise_time: unknown key; a sine manoeuvre takes: kind, angle_unit, "
                                       "amplitude, frequency, offset, start"]),
    (_with(kind='kind = "step"', frequency="rise_time = 1e-300"), ["manoeuvre: driver: step steer", "rise_time"]),
    (_with(kind='kind = "ramp"', amplitude="rate = -5", frequency="amplitude = 30"),
     ["manoeuvre: driver: ramp: rate", "same sign"]),
    (_with(kind='kind = "ramp"', amplitude="rate = 0", frequency=None), ["ramp: rate must not be 0"]),
    (_with(kind='kind = "table"', amplitude=None, frequency=None),
     ["manoeuvre: a table manoeuvre needs either file"]),
    (_with(kind='kind = "table"', amplitude='points = [[0, 0], [1, 1e308]]', frequency=None),
     ["manoeuvre.points[1]: the table entry 2: the angle"]),
    (_with(kind='kind = "table"', amplitude='points = [[0, 0], [5e-324, 1]]', frequency=None),
     ["faster than 100 rad/s"]),
    (_with(kind='kind = "table"', amplitude='points = [[0, 0], [0, 1]]', frequency=None),
     ["the table times must increase: entry 2"]),
    (_with(kind='kind = "table"', amplitude='points = [[0, 0], [1]]', frequency=None),
     ["manoeuvre.points[1]: is an array; give [time, angle] (s, deg)"]),
    (_with(kind='kind = "table"', amplitude='file = "missing.csv"', frequency=None),
     ["manoeuvre.file:", "missing.csv does not exist"]),
    (_with(plus='[instances.plnt]\nkind = "core"\n'), ["instances.plnt: unknown instance; instances: plant, "
                                                        "controller, tire, driver"]),
    (_with(plus='[instances.plant]\nkind = "nativ"\n'), ["instances.plant.kind: 'nativ' is not one of 'core', "
                                                            "'pythonfmu', 'native', 'fmu'"]),
    (_with(plus='[instances.plant]\nkind = "fmu"\n'), ["instances.plant.path: missing; kind 'fmu' needs"]),
    (_with(plus='[instances.plant]\npath = "nope.fmu"\n'), ["instances.plant.path:", "nope.fmu does not exist"]),
    (_with(plus='[instances.plant]\nkind = "core"\npath = "x.fmu"\n'), ["instances.plant.path: is given for kind "
                                                                          "'core'"]),
    (_with(plus='[instances.plant]\nkind = "core"\ncolour = 1\n'), ["instances.plant.colour: unknown key; an "
                                                                      "instance takes: kind, path, parameters"]),
    (_with(plus='[instances.plant.parameters]\nJ3 = 1.0\n'), ["instances.plant.parameters.J3: unknown parameter; "
                                                               "plant's parameters: J1, C1"]),
    (_with(plus='[instances.plant.parameters]\nJ1 = "heavy"\n'), ["instances.plant.parameters.J1: is the string "
                                                                   "'heavy'; give a number (kg.m2)"]),
    (_with(plus='[instances.plant.parameters]\nJ1 = 0.0\n'), ["instances.plant.parameters.J1: 0.0 is out of "
                                                               "range: must be >= 1e-06 and <= 1000"]),
    (_with(plus='[instances.tire.parameters]\nmode = 1.0\n'), ["instances.tire.parameters.mode: is the number 1.0; "
                                                                "give an integer"]),
    (_with(plus='[instances.tire.parameters]\nmode = 3\n'), ["instances.tire.parameters.mode: 3 is out of range"]),
    (_with(plus='[instances.tire.parameters]\nv_car = 3\n'), ["instances.tire.parameters.v_car: is an input "
                                                               "(the speed sets it)"]),
    (_with(plus='[instances.driver.parameters]\namplitude = 1.0\n'), ["instances.driver.parameters.amplitude: is set "
                                                                       "by [manoeuvre]"]),
    (_with(plus='[instances.controller.parameters]\nn_sections = 2\np_1 = 1e3\nz_1 = 50\n'), []),  # valid
    (_with(plus='[outputs]\nrecord = ["plant.tau_x"]\n'), ["outputs.record[0]: 'plant.tau_x': plant has no output "
                                                           "'tau_x'; its outputs: theta_1"]),
    (_with(plus='[outputs]\nrecord = "plant.tau_s"\n'), ["outputs.record: is the string 'plant.tau_s'; give an "
                                                         "array"]),
    (_with(plus='[outputs]\nrecord = ["plant.tau_s", "plant.tau_s"]\n'), ["recorded twice"]),
    (_with(plus='[outputs]\ninterval = 0\n'), ["outputs.interval: 0.0 must be > 0 (s)"]),
    (_with(plus='[outputs]\nformat = "mat"\n'), ["outputs.format: unknown key; [outputs] takes: record, interval"]),
    ("stop_time = 4\nstep = \n", ["not valid TOML: Invalid value (at line 2, column 8)"]),
    ("[manoeuvre\n", ["not valid TOML"]),
    (MINIMAL + MINIMAL, ["not valid TOML"]),
    ("x = " + "[" * 100_000 + "]" * 100_000 + "\n", ["not valid TOML here: arrays or tables nested too deeply"]),
    (_with(plus='[instances.plant]\npath = "a\\u0000b.fmu"\n'), ["instances.plant.path: 'a\\x00b.fmu' holds a control "
                                                                  "character"]),
    (_with(plus=f'[instances.plant]\npath = "{"x" * 5000}.fmu"\n'), ["instances.plant.path:", "not a usable path"]),
]


@pytest.mark.parametrize("text, expected", BAD_FILES)
def test_bad_file_is_one_line_naming_file_and_key(capsys, tmp_path, text, expected):
    path = write(tmp_path, text)
    if not expected:  # the valid control case
        run_cli(capsys, ["scenarios", "--check", str(path)])
        return
    line = usage_error(capsys, ["run", "--scenario-file", str(path), "--out", str(tmp_path / "o"), "--quiet"])
    assert line.startswith(f"eps-cosim: error: {path}: "), line
    for fragment in expected:
        assert fragment in line, (fragment, line)
    assert not (tmp_path / "o").exists()  # nothing ran, nothing was written


@pytest.mark.parametrize("content, expected", [
    (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\xff\xfe", "not a UTF-8 text file (byte 0 is not UTF-8)"),
    (b"stop_time = 4\x00\n", "not a text file (it holds NUL bytes)"),
    (b"", "stop_time: missing; it is required"),
])
def test_binary_or_empty_file(capsys, tmp_path, content, expected):
    path = tmp_path / "s.toml"
    path.write_bytes(content)
    line = usage_error(capsys, ["run", "--scenario-file", str(path), "--quiet", "--out", str(tmp_path / "o")])
    assert f"{path}: {expected}" in line


def test_missing_file_and_folder(capsys, tmp_path):
    line = usage_error(capsys, ["run", "--scenario-file", str(tmp_path / "nope.toml"), "--quiet"])
    assert f"{tmp_path / 'nope.toml'}: no such file" in line
    line = usage_error(capsys, ["scenarios", "--check", str(tmp_path)])
    assert f"{tmp_path}: is a folder" in line
    line = usage_error(capsys, ["scenarios", "--check", "x" * 5000 + ".toml"])
    assert "cannot be read: File name too long" in line


@pytest.mark.parametrize("csv_bytes, expected", [
    (b"time,angle_deg\n0,0\n1,x\n", "profile.csv line 3: the angle_deg value (field 2) is not a number"),
    (b"time,steer\n0,0\n", "profile.csv line 1: the header needs one angle column"),
    (b"t,angle_deg\n0,0\n", "the header needs one time column, 'time' or 'time_s'"),
    (b"time,angle\n0,0\n", "the column 'angle' has no unit"),
    (b"time,angle_deg\n", "no rows after the header"),
    (b"", "empty; give a header row"),
    (b"time,angle_deg\n0,0\n2,10\n1,5\n", "profile.csv line 4: the table times must increase: entry 3"),
    (b"time,angle_deg\n0,0\n1,800\n", "profile.csv line 3: the table entry 2: the angle"),
    (b"time,angle_deg\n0,0\n1\n", "profile.csv line 3: no angle_deg value"),
    (b"\xff\xfe\x00t\x00i", "not a UTF-8 text CSV file"),
    (b"time,angle_deg,angle_rad\n0,0,0\n", "the header needs one angle column"),
    (b"time,angle_deg\n0,0\n1,\"" + b"9" * 200_000 + b"\"\n", "line 3: not readable as CSV: field larger"),
])
def test_bad_table_csv_names_the_csv_line(capsys, tmp_path, csv_bytes, expected):
    (tmp_path / "profile.csv").write_bytes(csv_bytes)
    text = MINIMAL[:MINIMAL.index("[manoeuvre]")] + '[manoeuvre]\nkind = "table"\nfile = "profile.csv"\n'
    path = write(tmp_path, text)
    line = usage_error(capsys, ["scenarios", "--check", str(path)])
    assert line.startswith(f"eps-cosim: error: {path}: manoeuvre.file: ") and expected in line, line


@pytest.mark.parametrize("csv_bytes", [b"root:*:19000:0:99999:7:::\ndaemon:*:19000:0:99999:7:::\n",
                                       b"time,angle_deg\n0,0\nsecret-token-1234,5\n"])
def test_a_file_that_is_no_angle_table_is_named_never_quoted(capsys, tmp_path, csv_bytes):
    # A scenario's manoeuvre.file may be any path (/etc/shadow): its error names the file and line only.
    (tmp_path / "profile.csv").write_bytes(csv_bytes)
    text = MINIMAL[:MINIMAL.index("[manoeuvre]")] + '[manoeuvre]\nkind = "table"\nfile = "profile.csv"\n'
    line = usage_error(capsys, ["scenarios", "--check", str(write(tmp_path, text))])
    assert "profile.csv line" in line
    assert not any(part in line for part in ("root:*", "daemon", "secret-token", "99999")), line


def test_csv_unit_must_agree_with_angle_unit(tmp_path):
    (tmp_path / "profile.csv").write_text("time,angle_rad\n0,0\n1,0.5\n")
    text = MINIMAL[:MINIMAL.index("[manoeuvre]")] + '[manoeuvre]\nkind = "table"\nangle_unit = "deg"\nfile = "profile.csv"\n'
    with pytest.raises(ScenarioFileError, match="is in rad, but angle_unit says 'deg'"):
        load(write(tmp_path, text))


@pytest.mark.parametrize("argv, expected", [
    (["run", "parking", "--scenario-file", "x.toml"], "scenario parking and --scenario-file given: give one of a "
                                                      "scenario, --scenario-file FILE or --ssp FILE, not both"),
    (["run", "--scenario-file", "x.toml", "--ssp", "y.ssp"], "--scenario-file and --ssp given"),
    (["run", "parking", "--scenario-file", "x.toml", "--ssp", "y.ssp"], "not all three"),
    (["run", "--scenario-file", "x.toml", "--cores"], "--cores does not apply to --scenario-file"),
    (["run", "--scenario-file", "x.toml", "--fmu-all"], "--fmu-all does not apply to --scenario-file"),
    (["run"], "give a scenario (driving, driving-vehicle, parking), --scenario-file FILE or --ssp FILE"),
])
def test_conflicting_options(capsys, argv, expected):
    assert expected in usage_error(capsys, argv)


def test_user_fmu_of_another_interface_is_named(capsys, tmp_path, fmu_paths):
    text = MINIMAL + f'[instances.plant]\npath = "{fmu_paths["driver"]}"\n'
    line = usage_error(capsys, ["run", "--scenario-file", str(write(tmp_path, text)), "--quiet",
                                "--out", str(tmp_path / "o")])
    assert "does not have the interface of EpsPlant" in line


# --- the examples ----------------------------------------------------------------------------------------------

def _docs_blocks():
    text = (ROOT / "docs" / "scenarios.md").read_text()
    return re.findall(r"```toml\n(.*?)```", text, flags=re.S)


def test_every_example_is_in_the_docs_and_each_manoeuvre_has_one():
    files = sorted(EXAMPLES.glob("*.toml"))
    blocks = _docs_blocks()
    assert files and blocks
    kinds = set()
    for path in files:
        assert path.read_text() in blocks, f"{path.name} is not shown in docs/scenarios.md"
        kinds.add(load(path).scenario.parameters["driver"]["manoeuvre"])
    assert kinds == {MANOEUVRE_SINE, MANOEUVRE_STEP, MANOEUVRE_RAMP, MANOEUVRE_SINE_DWELL, MANOEUVRE_TABLE}
    # the parking example is the built-in, shown
    assert (EXAMPLES / "parking.toml").read_text() == dumps(SCENARIOS["parking"])


def _other_docs_blocks():
    """The TOML blocks of the docs that are not an example file (those run as files)."""
    files = {path.read_text() for path in EXAMPLES.glob("*.toml")}
    return [i for i, block in enumerate(_docs_blocks()) if block not in files]


@pytest.mark.parametrize("source", [f"examples/{p.name}" for p in sorted(EXAMPLES.glob("*.toml"))]
                         + [f"docs block {i}" for i in _other_docs_blocks()])
def test_every_example_runs(capsys, tmp_path, fmu_paths, source):
    for csv in EXAMPLES.glob("*.csv"):
        shutil.copy(csv, tmp_path / csv.name)
    if source.startswith("examples/"):
        text = (EXAMPLES / source.split("/", 1)[1]).read_text()
    else:
        text = _docs_blocks()[int(source.rsplit(" ", 1)[1])]
    path = write(tmp_path, text)
    fmus = [option for instance in ("plant", "controller", "tire", "driver")
            for option in ("--fmu", f"{instance}={fmu_paths[instance]}")
            if load(path).kinds[instance] == "pythonfmu"]
    summary = json.loads(run_cli(capsys, ["run", "--scenario-file", str(path), "--stop-time", "0.05", "--quiet",
                                          "--json", "--out", str(tmp_path / "o"), *fmus]))
    assert summary["status"] == "completed"
    data = read_csv(str(tmp_path / "o" / "result.csv"))
    assert np.all(np.isfinite(data["time"])) and data["time"][-1] == pytest.approx(0.05)


def test_a_file_whose_stop_time_and_step_make_too_many_steps_fails_its_check_naming_them(capsys, tmp_path):
    # --check said "ok"; the run then blamed --stop-time, which nobody had given.
    root = Path(__file__).resolve().parent.parent
    path = tmp_path / "long.toml"
    text = (root / "examples" / "scenarios" / "step-steer.toml").read_text()
    path.write_text(re.sub(r"(?m)^stop_time = .*$", "stop_time = 1e300", text))
    for argv in (["scenarios", "--check", str(path)], ["run", "--scenario-file", str(path), "--quiet"]):
        line = usage_error(capsys, argv + (["--out", str(tmp_path / "o")] if argv[0] == "run" else []))
        assert line == (f"eps-cosim: error: {path}: stop_time: 1e+300 s in steps of 0.0001 s would be 1e+304 "
                        "steps; at most 1e+08 are allowed: give a larger step or a smaller stop_time")


def test_a_scenario_file_with_a_byte_order_mark_reads_as_without(capsys, tmp_path):
    # Some editors start a UTF-8 file with a BOM; it was "Invalid statement (line 1, column 1)".
    root = Path(__file__).resolve().parent.parent
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + (root / "examples" / "scenarios" / "step-steer.toml").read_bytes())
    assert main(["scenarios", "--check", str(path)]) == 0
    assert "ok" in capsys.readouterr().out


def test_a_table_with_its_angle_column_twice_is_refused(tmp_path):
    # time,angle_deg,angle_deg was read, silently taking the last of the two columns.
    from cosim.scenarios.scenario_file import read_angle_csv

    table = tmp_path / "twice.csv"
    table.write_text("time,angle_deg,angle_deg\n0,0,0\n1,10,20\n")
    with pytest.raises(ScenarioFileError, match="the header needs one angle column"):
        read_angle_csv(table)
