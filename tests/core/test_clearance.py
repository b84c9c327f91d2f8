import pytest

from hotstick.core.clearance import MAD_TABLE, ClearanceError, minimum_approach_distance_m


def test_table_values_for_the_liveline_classes():
    assert minimum_approach_distance_m(10.0) == 0.65
    assert minimum_approach_distance_m(20.0) == 0.77
    assert minimum_approach_distance_m(35.0) == 0.77
    assert minimum_approach_distance_m(15.0) == 0.65  # upper end of its row
    assert minimum_approach_distance_m(15.05) == 0.77  # between rows: the higher row
    assert minimum_approach_distance_m(46.0) == 0.84


def test_never_below_the_superseded_table():
    old = {10.0: 0.64, 20.0: 0.72, 35.0: 0.72, 40.0: 0.77}
    for kv, mad in old.items():
        assert minimum_approach_distance_m(kv) >= mad


def test_rows_increase_with_voltage():
    values = [r.phase_to_ground_m for r in MAD_TABLE]
    assert values == sorted(values)


@pytest.mark.parametrize("kv", [0.0, -1.0, float("nan"), 80.0])
def test_outside_the_table_is_refused(kv):
    with pytest.raises(ClearanceError):
        minimum_approach_distance_m(kv)
