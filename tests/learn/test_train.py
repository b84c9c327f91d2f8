import csv
import dataclasses
import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from hotstick.learn.agents import load_agent, make_agent
from hotstick.learn.checkpoint import CheckpointError, load_checkpoint
from hotstick.learn.config import (
    BEFORE_THE_OPTION,
    ConfigError,
    TrainConfig,
    apply_preset,
    from_jsonable,
    load_config_file,
    to_jsonable,
)
from hotstick.learn.tasks import evaluation_task_for, task_config_for
from hotstick.learn.train import train
from hotstick.sim.task import RewardConfig, SimToReal
from hotstick.tools.cli import main


def _cfg(tmp_path: Path, **kw) -> TrainConfig:
    base = TrainConfig(
        algo="per-ddpg",
        family="paper",
        mode="random",
        seed=3,
        out=tmp_path / "run",
        total_steps=500,
        learning_starts=200,
        batch_size=32,
        hidden=(32, 32),
        buffer_size=2000,
        eval_every_episodes=10_000,
        eval_episodes=2,
        checkpoint_every_steps=250,
        updates_per_step=1.0,
    )
    return dataclasses.replace(base, **kw)


def _weights(path: Path) -> dict[str, torch.Tensor]:
    return load_checkpoint(path)["modules"]["actor"]


@pytest.mark.parametrize("algo", ["per-ddpg", "ddpg", "dqn"])
def test_a_short_run_writes_everything(tmp_path, algo):
    out = train(_cfg(tmp_path, algo=algo))
    for name in ("config.json", "progress.csv", "eval.csv", "checkpoint.pt", "final.pt", "policy.pt"):
        assert (out / name).exists(), name
    ck = load_checkpoint(out / "checkpoint.pt")
    assert ck["counters"]["global_step"] == 500
    assert ck["counters"]["updates"] == 500 - 200 + 1  # one per step from learning_starts on
    # Every step, less the last n_step - 1 of the unfinished episode (still in the n-step window), and
    # her_k hindsight copies of each step of every finished episode.
    with (out / "progress.csv").open() as f:
        finished = sum(int(r["length"]) for r in csv.DictReader(f))
    pending = min(ck["config"]["n_step"] - 1, 500 - finished)
    assert 0 < finished <= 500 and ck["replay"]["storage/size"] == 500 - pending + ck["config"]["her_k"] * finished
    assert (ck["config"]["her_k"], ck["config"]["n_step"]) == (2, 3)
    if algo == "dqn":  # nothing to choose between: asking for an actor is refused by name
        with pytest.raises(CheckpointError, match="no actor"):
            load_agent(out / "policy.pt", actor="target")
    else:
        assert load_agent(out / "policy.pt", actor="online")[1].deployed_actor == "online"


def test_an_n_step_run_replays_every_step_once_with_its_span(tmp_path):
    out = train(_cfg(tmp_path, n_step=3, her_k=1))
    ck = load_checkpoint(out / "checkpoint.pt")
    assert ck["config"]["n_step"] == 3
    with (out / "progress.csv").open() as f:
        finished = sum(int(r["length"]) for r in csv.DictReader(f))
    # Each step goes in once (those of the unfinished last episode once its window fills), and each
    # finished episode's steps once more as hindsight copies.
    size = int(ck["replay"]["storage/size"])
    assert 2 * finished <= size <= 500 + finished
    steps = np.asarray(ck["replay"]["storage/data/steps"])[:size]
    # Shorter spans only at an episode's end (and where a hindsight copy reaches its own target).
    assert set(np.unique(steps)) == {1.0, 2.0, 3.0} and np.mean(steps == 3.0) > 0.5


def test_warm_up_episodes_are_scripted_demonstrations(tmp_path):
    # Demonstrations reach targets; uniformly random warm-up actions on the same episodes almost never do.
    demo = train(_cfg(tmp_path / "demo", total_steps=1500, learning_starts=1500, demo_steps=1500))
    rand = train(_cfg(tmp_path / "rand", total_steps=1500, learning_starts=1500, demo_steps=0))

    def successes(run: Path) -> int:
        with (run / "progress.csv").open() as f:
            return sum(r["outcome"] == "success" for r in csv.DictReader(f))

    assert successes(demo) >= 5
    assert successes(demo) > 3 * successes(rand)


def test_the_best_periodic_evaluation_keeps_its_policy(tmp_path):
    out = train(_cfg(tmp_path, eval_every_episodes=4, eval_episodes=2))
    best = load_checkpoint(out / "best.pt")
    final = load_checkpoint(out / "checkpoint.pt")["counters"]
    with (out / "eval.csv").open() as f:
        evals = list(csv.DictReader(f))
    scores = [float(r["success_rate"]) - float(r["collision_rate"]) for r in evals]
    assert len(evals) >= 2
    assert final["best_score"] == max(scores)
    # The first evaluation reaching the best score wrote best.pt, at that step.
    assert best["counters"]["global_step"] == int(evals[scores.index(max(scores))]["step"])


def test_same_seed_same_weights(tmp_path):
    a = train(_cfg(tmp_path / "a"))
    b = train(_cfg(tmp_path / "b"))
    c = train(_cfg(tmp_path / "c", seed=4))
    wa, wb, wc = _weights(a / "policy.pt"), _weights(b / "policy.pt"), _weights(c / "policy.pt")
    for k in wa:
        torch.testing.assert_close(wa[k], wb[k], rtol=0, atol=0)
    assert any(not torch.equal(wa[k], wc[k]) for k in wa if wa[k].dtype.is_floating_point)


def test_a_killed_run_resumes_from_its_checkpoint(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    from hotstick.tools.train_cmd import recorded_config

    out = tmp_path / "killed"
    train_args = [
        "train",
        "--family",
        "paper",
        "--seed",
        "5",
        "--total-steps",
        "4000",
        "--learning-starts",
        "200",
        "--batch-size",
        "32",
        "--hidden",
        "32",
        "32",
        "--buffer-size",
        "5000",
        "--checkpoint-every-steps",
        "400",
        "--eval-every-episodes",
        "40",
        "--eval-episodes",
        "2",
        "--demo-bc-weight",  # the demonstrations kept apart for the BC term are checkpointed too
        "0.4",
    ]
    args = [sys.executable, "-m", "hotstick.tools.cli", *train_args, "--out", str(out)]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    while time.time() < deadline and not (out / "checkpoint.pt").exists():
        time.sleep(0.2)
    time.sleep(1.0)
    proc.send_signal(signal.SIGKILL)  # no clean-up: as if the machine died
    proc.wait()
    ck = load_checkpoint(out / "checkpoint.pt")  # whatever was last written is whole
    done_before = ck["counters"]["global_step"]
    assert 400 <= done_before < 4000 and ck["counters"]["checkpoint_step"] == done_before  # between episodes
    # A kill that lands during a write leaves its temporary (nothing can clean up after SIGKILL); the
    # resume removes any, as it does this one standing in for a write cut short.
    (out / ".checkpoint.pt.cut0short.tmp").write_bytes(b"half a checkpoint")
    recorded = recorded_config(out)  # what `--resume` labels its progress bar with
    assert (recorded.seed, recorded.total_steps, recorded.out) == (5, 4000, out)
    started_at = json.loads((out / "config.json").read_text())["code_version"]
    train(TrainConfig(out=out), resume=True)
    assert not list(out.rglob(".*.tmp"))  # no temporary left that could be mistaken for a checkpoint
    ck = load_checkpoint(out / "checkpoint.pt")
    assert ck["counters"]["global_step"] == 4000
    meta = json.loads((out / "config.json").read_text())  # the start's code version kept, the resume's added
    assert meta["code_version"] == started_at and len(meta["resumed_at"]) == 1

    # The resumed run retraced the killed one: the same episodes, evaluations and final weights as a
    # run never killed (the wall clock apart), and no episode logged twice.
    straight = tmp_path / "straight"
    assert main([*train_args, "--out", str(straight)]) == 0
    for name in ("progress", "eval"):
        a, b = (list(csv.DictReader((d / f"{name}.csv").open())) for d in (out, straight))
        for r in a + b:
            del r["wall_s"]
        assert a == b and len(a) > 2, name
    episodes = [int(r["episode"]) for r in csv.DictReader((out / "progress.csv").open())]
    assert episodes == list(range(1, len(episodes) + 1))
    wa, wb = _weights(out / "policy.pt"), _weights(straight / "policy.pt")
    for k in wa:
        torch.testing.assert_close(wa[k], wb[k], rtol=0, atol=0)


def test_a_finished_run_trains_on_to_a_larger_budget(tmp_path, capsys):
    cfg = _cfg(tmp_path)
    train(cfg)
    first = load_checkpoint(cfg.out / "final.pt")
    args = ["train", "--resume", str(cfg.out)]
    assert main([*args, "--total-steps", "500"]) == 2  # not an extension: refused before training
    assert main([*args, "--total-steps", "900", "--seed", "4"]) == 2  # the recorded config rules
    err = capsys.readouterr().err
    assert "would not extend" in err and "only --total-steps N may go with it, not: --seed 4" in err
    assert load_checkpoint(cfg.out / "checkpoint.pt")["counters"]["global_step"] == 500  # nothing touched

    assert main([*args, "--total-steps", "900"]) == 0
    ck = load_checkpoint(cfg.out / "final.pt")
    assert ck["counters"]["global_step"] == 900 and ck["counters"]["episode"] > first["counters"]["episode"]
    assert from_jsonable(ck["config"]).total_steps == 900
    meta = json.loads((cfg.out / "config.json").read_text())
    assert meta["extended_from"] == [500] and meta["config"]["total_steps"] == 900
    steps = [int(r["step"]) for r in csv.DictReader((cfg.out / "progress.csv").open())]
    assert steps == sorted(steps) and 500 < steps[-1] <= 900  # one log, on from where it stood
    moved = [not torch.equal(a, b) for a, b in zip(first["modules"]["actor"].values(), ck["modules"]["actor"].values())]
    assert any(moved)  # it trained on


def test_config_file_unknown_key_and_bad_values(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('algo = "ddpg"\nbatch_size = 32\nhidden = [64, 64]\n')
    cfg = load_config_file(p)
    assert cfg.algo == "ddpg" and cfg.hidden == (64, 64)
    # Each refused by the name of what is wrong.
    for line, name in (
        ("batch_sise = 32", "batch_sise"),
        ("gamma = 1.5", "gamma"),
        ("action_delay_steps = -1", "action_delay_steps"),
        ("action_smoothness = -0.1", "action_smoothness"),
        ("n_step = 0", "n_step"),
        ("collision_penalty = -1.0", "collision_penalty"),
        ("clearance_floor = 0", "clearance_floor"),
        ("line_contact_penalty = -1.0", "line_contact_penalty"),
        ("select_episodes = -1", "select_episodes"),
        ("select_window = 0", "select_window"),
        ("select_episodes = 5\nselect_seed = 10000", "select_seed"),
        ('deployed_actor = "average"', "deployed_actor"),
        ('algo = "sac"', "algo"),
        ('family = "transmission"', "family"),
    ):
        p.write_text(line + "\n")
        with pytest.raises(ConfigError, match=name):
            load_config_file(p)


def test_the_action_delay_reaches_the_task():
    assert task_config_for(TrainConfig()).sim2real.action_delay_steps == 0  # the controller's command path
    assert task_config_for(TrainConfig(action_delay_steps=1)).sim2real.action_delay_steps == 1
    task = task_config_for(TrainConfig(action_delay_steps=0, jerk_limited=False))
    assert task.sim2real.action_delay_steps == 0 and not task.jerk_limited
    assert task.sim2real.obs_noise_q_rad == SimToReal().obs_noise_q_rad  # the rest stays the default


def test_the_training_reward_shapes_training_only():
    cfg = TrainConfig(
        collision_penalty=30.0, near_clearance_penalty=1.0, line_contact_penalty=2.0, action_delay_steps=1
    )
    trained, evaluated = task_config_for(cfg), evaluation_task_for(cfg)
    assert (trained.reward.collision, trained.reward.near_clearance, trained.reward.line_contact) == (30.0, 1.0, 2.0)
    assert trained.reward.progress == RewardConfig().progress and trained.reward.success == RewardConfig().success
    assert evaluated.reward == RewardConfig()  # returns compare across runs
    assert dataclasses.replace(trained, reward=RewardConfig()) == evaluated  # same command path otherwise
    assert task_config_for(apply_preset(TrainConfig(preset="paper"))).reward == RewardConfig()  # the paper's reward
    assert task_config_for(TrainConfig()).reward.collision > RewardConfig().collision  # the default shapes it


def test_a_recorded_config_keeps_what_it_trained_with_before_an_option_existed():
    recorded = to_jsonable(TrainConfig(seed=4))
    for name in BEFORE_THE_OPTION:
        del recorded[name]
    cfg = from_jsonable(recorded)
    assert cfg.seed == 4 and (cfg.her_k, cfg.collision_penalty, cfg.action_delay_steps) == (0, 10.0, 1)
    assert make_agent(cfg).deployed_actor == "online"  # a run from before the option shipped its online actor
    averaged = make_agent(TrainConfig())
    assert averaged.policy is averaged.actor_target  # the default reaches the agent evaluation and export use
    paper = apply_preset(TrainConfig(preset="paper"))
    assert (paper.deployed_actor, paper.n_step, paper.clearance_slowdown_m) == ("online", 1, 0.0)  # the paper's DDPG
    assert task_config_for(cfg).reward == RewardConfig()  # a run recorded before the reward options keeps it
    assert from_jsonable(to_jsonable(TrainConfig())) == TrainConfig()  # a config that names them keeps them


def test_cli_refuses_bad_input_before_training(tmp_path, capsys):
    p = tmp_path / "c.toml"
    p.write_text("learning_rate = 1.0\n")
    assert main(["train", "--config", str(p), "--out", str(tmp_path / "x")]) == 2
    assert "learning_rate" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    with pytest.raises(SystemExit):
        main(["train", "--algo", "sac"])


def test_checkpoints_are_loaded_safely_and_checked(tmp_path):
    bad = tmp_path / "x.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError):
        load_checkpoint(bad)

    class Evil:
        def __reduce__(self):
            return (Path.touch, (tmp_path / "pwned",))

    evil = tmp_path / "evil.pt"
    evil.write_bytes(pickle.dumps({"format": "hotstick.checkpoint/1", "x": Evil()}))
    with pytest.raises(CheckpointError):
        load_checkpoint(evil)
    assert not (tmp_path / "pwned").exists()  # weights_only: nothing in the file ran

    out = train(_cfg(tmp_path, total_steps=250))
    payload = torch.load(out / "policy.pt", weights_only=True)
    payload["observation_layout"] = payload["observation_layout"].replace('"size": 90', '"size": 89')
    torch.save(payload, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="observation layout"):
        load_checkpoint(tmp_path / "other.pt")


def test_eval_command_writes_the_paper_keys(tmp_path, capsys):
    import json

    out = train(_cfg(tmp_path, total_steps=250, action_delay_steps=0))
    js = tmp_path / "e.json"
    assert (
        main(
            [
                "eval",
                "--policy",
                str(out / "policy.pt"),
                "--scenarios",
                "paper",
                "--episodes",
                "4",
                "--json",
                str(js),
                "--quiet",
            ]
        )
        == 0
    )
    r = json.loads(js.read_text())
    for k in (
        "episodes",
        "success_rate",
        "collision_rate",
        "incomplete_rate",
        "per_region",
        "mean_return",
        "min_clearance_m",
    ):
        assert k in r
    assert r["episodes"] == 4
    assert sum(r["per_region"][k]["episodes"] for k in ("1", "2", "3")) == 4
    assert abs(r["success_rate"] + r["collision_rate"] + r["incomplete_rate"] - 1) < 1e-9
    assert np.isfinite(r["mean_return"])
    assert "| all |" in capsys.readouterr().out
    assert r["action_delay_steps"] == 0 and r["jerk_limited"]  # evaluated on the task it was trained on


def test_a_policy_is_evaluated_on_the_command_path_it_was_trained_on():
    from hotstick.learn.config import to_jsonable
    from hotstick.learn.policies import task_for_training_config

    assert (
        task_for_training_config(None).sim2real.action_delay_steps == 1
    )  # an artifact that does not say: the default task
    old = to_jsonable(TrainConfig())
    del old["action_delay_steps"]  # a config from before the option
    assert task_for_training_config(old).sim2real.action_delay_steps == 1
    newer = {**to_jsonable(TrainConfig(action_delay_steps=0, jerk_limited=False)), "an_option_from_later": 3}
    task = task_for_training_config(newer)
    assert task.sim2real.action_delay_steps == 0 and not task.jerk_limited


def test_a_checkpoint_of_an_older_layout_is_evaluated_on_its_fields_and_not_trained_on(tmp_path):
    # An obs/1 checkpoint (84 floats: everything but the setpoint acceleration), made from a real one
    # by keeping the first 84 inputs of every observation-sized tensor.
    import json

    from hotstick.core.observation import LAYOUT, ObservationLayout
    from hotstick.learn.agents import load_agent
    from hotstick.learn.policies import load_policy

    out = train(_cfg(tmp_path, total_steps=250))
    payload = torch.load(out / "policy.pt", weights_only=True)
    old = ObservationLayout(LAYOUT.fields[:-1], "hotstick.obs/1")
    n, full = old.size, LAYOUT.size
    for sd in payload["modules"].values():
        for k, v in sd.items():
            if k.endswith(("norm.mean", "norm.var")) and v.shape == (full,):
                sd[k] = v[:n].clone()
            elif k.endswith("net.0.weight") and v.shape[1] in (full, full + 6):
                sd[k] = torch.cat([v[:, :n], v[:, full:]], dim=1).clone()  # a critic's action inputs stay
    payload["observation_layout"] = json.dumps(old.to_dict())
    torch.save(payload, tmp_path / "old.pt")

    with pytest.raises(CheckpointError, match="only evaluation"):
        load_checkpoint(tmp_path / "old.pt")  # training on needs this build's layout
    agent, _, ck = load_agent(tmp_path / "old.pt", older_layout_ok=True)
    assert ck["layout"] == old and agent.actor.norm.mean.shape == (n,)
    act, _ = load_policy(tmp_path / "old.pt")
    obs = np.random.default_rng(0).normal(size=full).astype(np.float32)
    a = act(obs)
    obs[n:] = 9.0  # the acceleration it never saw does not reach it
    np.testing.assert_array_equal(act(obs), a)
    assert a.shape == (6,) and np.all(np.abs(a) <= 1.0)
