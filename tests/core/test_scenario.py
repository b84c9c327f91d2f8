import copy
import json

import numpy as np
import pytest

from hotstick.core.scenario import ScenarioError, load_scenario, parse_scenario, region_of, save_scenario
from hotstick.sim.episodes import shipped_scenarios

GOOD = {
    "schema": "hotstick.scenario/1",
    "name": "crossarm-10kv",
    "voltage_kv": 10.0,
    "clearance_m": None,
    "position_uncertainty_m": 0.02,
    "tool": {"length_m": 0.8, "radius_m": 0.02},
    "conductors": [{"name": "B", "p0": [0.7, -1.5, 1.75], "p1": [0.7, 1.5, 1.75], "radius_m": 0.0095}],
    "obstacles": [
        {"name": "insulator_B", "shape": "cylinder", "p0": [0.7, 0.0, 1.55], "p1": [0.7, 0.0, 1.74], "radius_m": 0.06},
        {
            "name": "crossarm",
            "shape": "box",
            "center": [0.7, 0.0, 1.5],
            "half_extents_m": [0.05, 1.2, 0.05],
            "yaw_rad": 0.0,
        },
    ],
    "episodes": [
        {
            "target_xyz": [0.7, 0.3, 1.75],
            "q0_rad": [0, -1.57, 1.57, -1.57, -1.57, 0],
            "region": 3,
            "target_conductor": "B",
        }
    ],
}


def test_design_example_parses():
    sc = parse_scenario(GOOD)
    assert sc.clearance_m == 0.65  # from the table for 10 kV
    assert sc.episodes[0].target_conductor == "B"
    assert sc.tool.length_m == 0.8


def test_defaults_fill_in():
    raw = copy.deepcopy(GOOD)
    del raw["position_uncertainty_m"], raw["tool"], raw["episodes"][0]["region"], raw["episodes"][0]["target_conductor"]
    sc = parse_scenario(raw)
    assert sc.position_uncertainty_m == 0.02
    assert sc.tool is None
    assert sc.episodes[0].region == 3  # computed from azimuth
    assert sc.episodes[0].target_conductor == "B"  # nearest axis


def test_regions_by_azimuth():
    assert region_of(np.array([1.0, 0.0, 1.0])) == 1
    assert region_of(np.array([1.0, -1.0, 1.0])) == 2
    assert region_of(np.array([1.0, 1.0, 1.0])) == 3


def _broken(mutate):
    raw = copy.deepcopy(GOOD)
    mutate(raw)
    return raw


BROKEN = [
    ("schema", lambda r: r.update(schema="hotstick.scenario/2")),
    ("voltage_kv", lambda r: r.update(voltage_kv="ten")),
    ("voltage_kv", lambda r: r.update(voltage_kv=500.0)),
    ("conductors[0].radius_m", lambda r: r["conductors"][0].update(radius_m=-0.01)),
    ("conductors[0].p1", lambda r: r["conductors"][0].update(p1=[0.7, -1.5, 1.75])),
    ("conductors[0].p0", lambda r: r["conductors"][0].update(p0=[0.7, 1.5])),
    ("obstacles[1].half_extents_m[1]", lambda r: r["obstacles"][1].update(half_extents_m=[0.05, 0.0, 0.05])),
    ("obstacles[0].shape", lambda r: r["obstacles"][0].update(shape="sphere")),
    ("obstacles[1].name", lambda r: r["obstacles"][1].update(name="B")),
    ("episodes[0].q0_rad[1]", lambda r: r["episodes"][0]["q0_rad"].__setitem__(1, 7.0)),
    ("episodes[0].target_conductor", lambda r: r["episodes"][0].update(target_conductor="Z")),
    ("episodes[0].region", lambda r: r["episodes"][0].update(region=4)),
    ("clearance_m", lambda r: r.update(clearance_m=0.3)),
    ("", lambda r: r.update(colour="red")),
    ("episodes[0]", lambda r: r["episodes"][0].pop("q0_rad")),
]


@pytest.mark.parametrize(("field", "mutate"), BROKEN, ids=[b[0] or "extra-key" for b in BROKEN])
def test_broken_files_are_refused_naming_the_field(field, mutate):
    with pytest.raises(ScenarioError) as info:
        parse_scenario(_broken(mutate), "test.json")
    err = info.value
    assert err.field == field
    assert str(err).startswith("test.json: ")
    assert err.reason


def test_non_finite_numbers_are_refused(tmp_path):
    p = tmp_path / "nan.json"
    p.write_text(json.dumps(GOOD).replace("1.75]", "NaN]", 1))
    with pytest.raises(ScenarioError, match=r"finite|number"):
        load_scenario(p)


def test_unreadable_and_malformed_files(tmp_path):
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{ not json")
    with pytest.raises(ScenarioError, match="not valid JSON"):
        load_scenario(bad)
    y = tmp_path / "bad.yaml"
    y.write_text("a: [1, 2\n")
    with pytest.raises(ScenarioError, match="not valid YAML"):
        load_scenario(y)
    y.write_text("!!python/object/apply:os.system ['echo hi']\n")
    with pytest.raises(ScenarioError):
        load_scenario(y)  # the safe loader refuses to build objects


def test_yaml_is_accepted(tmp_path):
    import yaml

    p = tmp_path / "s.yaml"
    p.write_text(yaml.safe_dump(GOOD))
    assert load_scenario(p).name == "crossarm-10kv"


def test_round_trip_through_a_file(tmp_path):
    sc = parse_scenario(GOOD)
    save_scenario(sc, tmp_path / "out.json")
    again = load_scenario(tmp_path / "out.json")
    assert again.to_dict() == sc.to_dict()


@pytest.mark.parametrize("path", shipped_scenarios(), ids=lambda p: p.stem)
def test_shipped_scenarios_are_valid(path):
    sc = load_scenario(path)
    assert sc.episodes


def test_json_schema_is_shipped_and_is_a_valid_schema():
    import jsonschema

    from hotstick.core.scenario import json_schema

    jsonschema.Draft202012Validator.check_schema(json_schema())
