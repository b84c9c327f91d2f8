import json
import re
import shutil

from hotstick.harness.sweep_jobs import trial_progress
from hotstick.tools.cli import main


def test_a_tiny_sweep_trains_evaluates_and_tabulates(tmp_path):
    out = tmp_path / "sweep"
    args = [
        "sweep",
        "--out",
        str(out),
        "--algos",
        "per-ddpg",
        "ddpg",
        "--seeds",
        "1",
        "--total-steps",
        "300",
        "--eval-episodes",
        "2",
    ]
    assert main(args) == 0
    report = json.loads((out / "sweep.json").read_text())
    assert set(report["algos"]) == {"per-ddpg", "ddpg"}
    assert len(report["algos"]["ddpg"]["success_rate"]) == 1
    md = (out / "sweep.md").read_text()
    assert "| per-ddpg |" in md and "| ddpg |" in md
    assert (out / "reward.png").stat().st_size > 5000 and (out / "success.png").exists()
    assert (out / "success-by-step.png").stat().st_size > 5000
    # Resumable: a second call finds every run done and only rebuilds the tables.
    assert main(args) == 0

    # A policy trained elsewhere enters the tables with its folder of policy.pt and evaluation; an
    # evaluation drawn with another seed is done again.
    elsewhere = out / "paper-random-ddpg-s2"
    elsewhere.mkdir()
    shutil.copy(out / "paper-random-ddpg-s1" / "policy.pt", elsewhere / "policy.pt")
    stale = json.loads((out / "paper-random-ddpg-s1" / "eval-paper-2.json").read_text())
    (elsewhere / "eval-paper-2.json").write_text(json.dumps({**stale, "seed": 1, "success_rate": 7.0}))
    again = ["sweep", "--out", str(out), "--algos", "ddpg", "--seeds", "1", "2", "--total-steps", "300"]
    assert main([*again, "--eval-episodes", "2"]) == 0
    report = json.loads((out / "sweep.json").read_text())
    assert len(report["algos"]["ddpg"]["success_rate"]) == 2 and 7.0 not in report["algos"]["ddpg"]["success_rate"]
    assert json.loads((elsewhere / "eval-paper-2.json").read_text())["seed"] == report["eval_seed"]
    assert "(1 of 2 runs logged)" in (out / "sweep.md").read_text()


def test_a_single_target_sweep_is_evaluated_on_its_training_target(tmp_path):
    out = tmp_path / "sweep"
    args = ["sweep", "--out", str(out), "--algos", "ddpg", "--seeds", "1", "--mode", "single"]
    assert main([*args, "--total-steps", "300", "--eval-episodes", "2", "--train-options=--demo-bc-weight 0.3"]) == 0
    cfg = json.loads((out / "paper-single-ddpg-s1" / "config.json").read_text())["config"]
    assert cfg["demo_bc_weight"] == 0.3 and cfg["total_steps"] == 300  # every run gets the options
    ev = json.loads((out / "paper-single-ddpg-s1" / "eval-paper-single-2.json").read_text())
    assert ev["episode"] == 0 and ev["episodes"] == 2
    assert "on the training target" in (out / "sweep.md").read_text()


def test_a_sweep_refuses_bad_train_options_before_any_run(tmp_path, capsys):
    out = tmp_path / "sweep"
    for bad, says in (("--no-such-option 3", "not options of hotstick train"), ("--max-speed-fraction 2", "max_speed")):
        assert main(["sweep", "--out", str(out), "--algos", "ddpg", "--seeds", "1", f"--train-options={bad}"]) == 2
        assert says in capsys.readouterr().err
        assert not any(out.glob("*/config.json"))


def test_a_sweep_on_ray_runs_each_trial_as_a_task_and_writes_the_tables(local_ray, tmp_path, capsys):
    out = tmp_path / "sweep"
    args = ["sweep", "--out", str(out), "--algos", "per-ddpg", "ddpg", "--seeds", "1", "--total-steps", "2000"]
    assert main([*args, "--eval-episodes", "2", "--backend", "ray"]) == 0
    report = json.loads((out / "sweep.json").read_text())
    assert set(report["algos"]) == {"per-ddpg", "ddpg"}
    for algo in ("per-ddpg", "ddpg"):
        run = out / f"paper-random-{algo}-s1"
        assert (run / "policy.pt").exists() and (run / "eval-paper-2.json").exists()
        line = trial_progress(run)  # what the progress lines say of a trial: steps, success, steps/s
        assert re.fullmatch(r"[\d,]+ steps, .+, \d+ steps/s", line) and int(line.split()[0].replace(",", "")) > 1500
    assert "| per-ddpg |" in (out / "sweep.md").read_text()
    assert "train: done: paper-random-ddpg-s1" in capsys.readouterr().out


def test_a_job_on_another_node_gets_its_files_and_sends_back_what_it_wrote(local_ray, tmp_path):
    # As on a worker of another machine: the job runs in a folder of its own, filled with what it
    # reads; what it wrote comes back as an archive and lands in the sweep folder as if run there.
    from hotstick.harness.sweep_jobs import Job, pack, run_job, unpack

    sweep = tmp_path / "sweep"
    (sweep / "r").mkdir(parents=True)
    (sweep / "r" / "input.txt").write_text("sent along")
    job = Job(
        ("scenarios", "generate", "--family", "paper", "--out", "r/scene.json", "--n", "2"),
        "r",
        "r.log",
        sends=("r/input.txt",),
        returns=("r/scene.json",),
    )
    task = local_ray.remote(run_job)
    rc, back = local_ray.get(task.remote(job, str(sweep), pack(sweep, job.sends), "another-node"))
    assert rc == 0 and not (sweep / "r" / "scene.json").exists()  # nothing written here by the job itself
    unpack(back, sweep)
    assert json.loads((sweep / "r" / "scene.json").read_text())["episodes"]
    assert "wrote r/scene.json" in (sweep / "r.log").read_text()


def test_a_failed_trial_is_reported_and_the_others_are_tabulated(tmp_path, capsys):
    out = tmp_path / "sweep"
    broken = out / "paper-random-dqn-s1"
    broken.mkdir(parents=True)
    (broken / "checkpoint.pt").write_bytes(b"not a checkpoint")  # resumed, and refused
    args = ["sweep", "--out", str(out), "--algos", "ddpg", "dqn", "--seeds", "1", "--total-steps", "300"]
    assert main([*args, "--eval-episodes", "2"]) == 1
    assert "failed: paper-random-dqn-s1" in capsys.readouterr().err
    assert set(json.loads((out / "sweep.json").read_text())["algos"]) == {"ddpg"}
