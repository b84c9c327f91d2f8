"""`hotstick hil-faults`: faults injected while the shipped policy moves the arm, with the detection
and reaction figures of docs/hil.md's catalogue taken from the physics."""

import json

from hotstick.tools.cli import main


def test_faults_on_a_moving_arm_are_detected_at_once_and_the_arm_comes_to_rest(tmp_path):
    out = tmp_path / "faults"
    args = ["hil-faults", "--kinds", "nan_policy", "drive_fault", "--duration-s", "1.5"]  # the default --at-s
    assert main([*args, "--out", str(out)]) == 0
    r = json.loads((out / "report.json").read_text())
    assert r["cycle_hz"] == 100 and r["all_handled"]
    rows = {row["kind"]: row for row in r["kinds"]}
    assert rows["nan_policy"]["cause"].startswith("policy: nonfinite_output")
    assert rows["drive_fault"]["cause"].startswith("a drive left operation enabled")
    assert "0x8611" in rows["drive_fault"]["emcy"]
    for row in rows.values():
        assert row["injected"] and row["invariants_ok"] and row["at_rest"]
        assert row["speed_at_fault_rad_s"] > 0.1  # the policy was moving the arm
        assert 0 <= row["detected_after_s"] <= 0.01  # the same or the next cycle
        # At rest some time after the fault, and not before a jerk-limited stop from that speed could be.
        assert 0.02 < row["rest_after_s"] < 1.0
    md = (out / "report.md").read_text()
    assert "| `drive_fault` |" in md and "| `nan_policy` |" in md


def test_an_unknown_fault_kind_is_refused(tmp_path, capsys):
    assert main(["hil-faults", "--kinds", "meteor", "--out", str(tmp_path / "x")]) == 2
    assert "unknown fault kind 'meteor'" in capsys.readouterr().err
