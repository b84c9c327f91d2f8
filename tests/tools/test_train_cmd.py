from pathlib import Path

from learn.config import TrainConfig
from tools.train_cmd import recorded_config


def test_a_run_without_a_readable_config_is_labelled_with_the_defaults(tmp_path: Path):
    # `--resume` of a folder whose config.json is missing or broken still reaches `train`, which
    # then names what is wrong with the checkpoint; the label falls back to the defaults.
    assert recorded_config(tmp_path) == TrainConfig(out=tmp_path)
    (tmp_path / "config.json").write_text('{"config": {"seed": ')
    assert recorded_config(tmp_path) == TrainConfig(out=tmp_path)
    (tmp_path / "config.json").write_text('{"config": {"no_such_field": 1}}')
    assert recorded_config(tmp_path) == TrainConfig(out=tmp_path)
