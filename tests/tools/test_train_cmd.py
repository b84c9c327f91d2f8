from pathlib import Path

from hotstick.learn.config import TrainConfig
from hotstick.tools.train_cmd import recorded_config


def test_a_run_without_a_readable_config_is_labelled_with_the_defaults(tmp_path: Path):
    # `--resume` of a folder whose config.json is missing or broken still reaches `train`, which
    # then names what is wrong with the checkpoint; the label falls back to the defaults.
    assert recorded_config(tmp_path) == TrainConfig(out=tmp_path)
    (tmp_path / "config.json").write_text('{"config": {"seed": ')
    assert recorded_config(tmp_path) == TrainConfig(out=tmp_path)
    (tmp_path / "config.json").write_text('{"config": {"no_such_field": 1}}')
    assert recorded_config(tmp_path) == TrainConfig(out=tmp_path)


def test_the_family_sets_the_budget_and_the_floor_unless_they_are_given(tmp_path: Path, monkeypatch):
    from hotstick.learn import config
    from hotstick.learn.config import FAMILY_DEFAULTS, from_jsonable, load_config_file, to_jsonable
    from hotstick.tools.train_cmd import parse_train_options

    paper, liveline = parse_train_options([]), parse_train_options(["--family", "liveline"])
    assert (paper.total_steps, paper.clearance_floor) == (600_000, 0.2)
    assert (liveline.total_steps, liveline.clearance_floor) == (600_000, 0.2)
    assert set(FAMILY_DEFAULTS["paper"]) == set(FAMILY_DEFAULTS["liveline"])
    given = parse_train_options(["--family", "liveline", "--total-steps", "1000", "--clearance-floor", "0.5"])
    assert (given.total_steps, given.clearance_floor) == (1000, 0.5)
    # Resolved after the file and the flags: a file's family overridden by a flag takes the flag's.
    # Different defaults for liveline, so that which family's were taken can be seen.
    monkeypatch.setitem(config.FAMILY_DEFAULTS, "liveline", {"total_steps": 400_000, "clearance_floor": 0.3})
    f = tmp_path / "c.toml"
    f.write_text('family = "paper"\nseed = 7\n')
    cfg = parse_train_options(["--family", "liveline"], load_config_file(f))
    assert (cfg.seed, cfg.total_steps, cfg.clearance_floor) == (7, 400_000, 0.3)
    f.write_text('family = "liveline"\ntotal_steps = 2000\n')
    cfg = parse_train_options([], load_config_file(f))
    assert (cfg.total_steps, cfg.clearance_floor) == (2000, 0.3)
    # A recorded run from before the option trained with the floor of then, whatever its family.
    old = to_jsonable(TrainConfig(family="paper"))
    del old["clearance_floor"]
    assert from_jsonable(old).clearance_floor == 0.3


def test_a_preset_comes_before_the_config_file_and_the_flags(tmp_path: Path):
    from hotstick.learn.config import PAPER_PRESET, read_config_file
    from hotstick.tools.train_cmd import parse_train_options

    paper = parse_train_options(["--preset", "paper"])
    assert all(getattr(paper, k) == v for k, v in PAPER_PRESET.items())
    # A flag wins over the preset (it used to be overwritten by it without a word).
    cfg = parse_train_options(["--preset", "paper", "--batch-size", "128", "--twin-critics"])
    assert (cfg.batch_size, cfg.twin_critics, cfg.buffer_size) == (128, True, PAPER_PRESET["buffer_size"])
    # So does a config file's key, whether the file or a flag names the preset.
    f = tmp_path / "c.toml"
    f.write_text('preset = "paper"\nn_step = 3\n')
    base, keys = read_config_file(f)
    cfg = parse_train_options([], base, file_keys=keys)
    assert (cfg.n_step, cfg.gamma) == (3, PAPER_PRESET["gamma"])
    f.write_text("n_step = 2\n")
    base, keys = read_config_file(f)
    cfg = parse_train_options(["--preset", "paper"], base, file_keys=keys)
    assert (cfg.n_step, cfg.her_k) == (2, PAPER_PRESET["her_k"])
