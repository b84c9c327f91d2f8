import numpy as np

from hotstick.sim.episodes import FixedEpisode, default_scenario
from hotstick.sim.render import render_episode
from hotstick.sim.scripted import ScriptedReach
from hotstick.sim.task import Outcome, make_env


def test_png_still_and_video(tmp_path):
    import imageio.v3 as iio

    sc = default_scenario("liveline")
    env = make_env(FixedEpisode(sc, 0), seed=0)
    r = render_episode(
        env,
        lambda task: ScriptedReach(sc, task.episode),
        tmp_path / "ep.mp4",
        width=160,
        height=120,
        still_out=tmp_path / "ep.png",
    )
    assert r.outcome == Outcome.SUCCESS
    video = iio.imread(tmp_path / "ep.mp4")
    assert video.shape[0] == r.frames == r.steps + 1
    still = iio.imread(tmp_path / "ep.png")
    assert still.shape == (120, 160, 3)
    # The clearance zone is drawn: the still is not just ground and sky (translucent red pixels).
    reddish = (still[..., 0].astype(int) - still[..., 2].astype(int)) > 30
    assert reddish.mean() > 0.01
    assert np.std(still) > 10
