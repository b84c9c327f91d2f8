"""Off-screen rendering of an episode to MP4 (or a PNG still), clearance zones and target drawn.

The zones are the translucent capsules of radius conductor + MAD (geom group 3, shown here); the
target is a green sphere and the tip leaves a trail of blue dots, so a still shows the path taken.
Set MUJOCO_GL=egl on a machine without a display (the `sim` package does so on headless Linux).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from hotstick.sim.task import LiveLineReach, Outcome

Policy = Callable[[np.ndarray], np.ndarray]
PolicyFactory = Callable[[LiveLineReach], Policy]
"""Called after each reset with the task, so a scripted policy can plan on the episode it got."""

_TRAIL_RGBA = np.array([0.1, 0.45, 1.0, 0.9], np.float32)


@dataclass(frozen=True)
class RenderResult:
    outcome: Outcome
    steps: int
    frames: int
    min_conductor_margin_m: float
    final_tip_distance_m: float
    path: Path


def _option() -> mujoco.MjvOption:
    opt = mujoco.MjvOption()
    opt.geomgroup[:] = 1  # every group, the clearance zones (group 3) included
    opt.sitegroup[:] = 1
    return opt


def _frame(renderer: mujoco.Renderer, physics, camera: str, trail: list[np.ndarray]) -> np.ndarray:
    renderer.update_scene(physics.data.ptr, camera=camera, scene_option=_option())
    scn = renderer.scene
    for p in trail[:: max(1, len(trail) // 150)]:
        if scn.ngeom >= scn.maxgeom:
            break
        mujoco.mjv_initGeom(
            scn.geoms[scn.ngeom],
            mujoco.mjtGeom.mjGEOM_SPHERE,
            np.array([0.009, 0.0, 0.0]),
            p,
            np.eye(3).ravel(),
            _TRAIL_RGBA,
        )
        scn.ngeom += 1
    return renderer.render()


def render_episode(
    env,
    policy_factory: PolicyFactory,
    out: str | Path,
    *,
    width: int = 640,
    height: int = 480,
    camera: str = "overview",
    still_out: str | Path | None = None,
) -> RenderResult:
    """Run one episode of a dm_control Environment and write it: `.png` a still of the last frame
    with the tip's trail, anything else (`.mp4`, `.gif`) a video at the policy rate. `still_out`
    writes that still as well, from the same run."""
    import imageio.v3 as iio

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    still = out.suffix.lower() == ".png"
    ts = env.reset()
    policy = policy_factory(env.task)
    physics = env.physics
    trail: list[np.ndarray] = []
    frames: list[np.ndarray] = []
    steps = 0
    with mujoco.Renderer(physics.model.ptr, height, width) as renderer:
        if not still:
            frames.append(_frame(renderer, physics, camera, trail))
        while not ts.last():
            ts = env.step(policy(ts.observation["observation"]))
            steps += 1
            trail.append(physics.named.data.site_xpos["tip"].copy())
            if not still:
                frames.append(_frame(renderer, physics, camera, trail))
        if still or still_out is not None:
            last = _frame(renderer, physics, camera, trail)
    if still_out is not None:
        iio.imwrite(Path(still_out), last)
    if still:
        frames.append(last)
        iio.imwrite(out, last)
    else:
        fps = max(1, round(1.0 / env.control_timestep()))
        iio.imwrite(out, np.stack(frames), fps=fps)
    o = ts.observation
    return RenderResult(
        Outcome(int(o["outcome"])),
        steps,
        len(frames),
        float(o["min_conductor_margin_m"]),
        float(o["tip_distance_m"]),
        out,
    )


def render_trajectory(
    env,
    q_rad: np.ndarray,
    out: str | Path,
    *,
    fps: int = 20,
    cycle_s: float,
    width: int = 640,
    height: int = 480,
    camera: str = "overview",
    still_out: str | Path | None = None,
) -> int:
    """Render joint positions recorded elsewhere (the HIL harness's measured feedback, one row per
    control cycle) in the scene of `env`'s current episode: a video at `fps`, and optionally a still
    of the last pose with the tip's trail. Returns the number of frames written."""
    import imageio.v3 as iio

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    physics = env.physics
    every = max(1, round(1.0 / (fps * cycle_s)))
    trail: list[np.ndarray] = []
    frames: list[np.ndarray] = []
    with mujoco.Renderer(physics.model.ptr, height, width) as renderer:
        for i, q in enumerate(np.asarray(q_rad, float)):
            with physics.reset_context():
                physics.data.qpos[: q.size] = q
                physics.data.qvel[:] = 0.0
            trail.append(physics.named.data.site_xpos["tip"].copy())
            if i % every == 0 or i == len(q_rad) - 1:
                frames.append(_frame(renderer, physics, camera, trail))
    if not frames:
        raise ValueError("no joint positions to render")
    iio.imwrite(out, np.stack(frames), fps=fps)
    if still_out is not None:
        iio.imwrite(Path(still_out), frames[-1])
    return len(frames)
