import numpy as np

from hotstick.core.compiled import CompiledFunction
from hotstick.core.geometry import segment_pair_distances
from hotstick.core.kinematics import Kinematics
from hotstick.core.observation import (
    LAYOUT,
    N_ARM,
    RANGE_M,
    SLICES,
    ObservationBuilder,
    ObservationLayout,
    _build_function,
)
from hotstick.core.robot import HOME_Q_RAD, RobotDescription
from hotstick.core.scene import SceneGeometry
from hotstick.sim.episodes import default_scenario


def _reference(kin, scene, q, target_conductor):
    """The same clearances computed in plain numpy."""
    segs = kin.segments(q)
    radii = np.array([c.radius_m for c in kin.capsules])
    radii[-1] = kin.tool_params[1]
    nc = scene.n_conductors
    d = segment_pair_distances(segs, radii, scene.hazard_segments_m, scene.hazard_radii_m).distance_m
    margin = (d[:N_ARM, :nc] - scene.clearance_m).min(axis=1) if nc else np.full(N_ARM, np.inf)
    obst = d[:, nc:].copy()
    tool_c = np.full((len(segs), nc), np.inf)
    tool_c[-1] = d[-1, :nc]
    if target_conductor >= 0:
        tool_c[-1, target_conductor] = np.inf
    ground = segs[:, :, 2].min(axis=1) - radii
    allobs = np.concatenate([obst, tool_c, ground[:, None]], axis=1)
    return margin, allobs.min(axis=1)


def test_layout_is_data_and_round_trips():
    assert LAYOUT.size == sum(n for _, n in LAYOUT.fields) == 90
    again = ObservationLayout.from_dict(LAYOUT.to_dict())
    assert again == LAYOUT


def test_clearances_match_numpy_reference_on_random_configurations():
    for name in ("liveline", "paper"):
        sc = default_scenario(name)
        kin = Kinematics(RobotDescription(tool=sc.tool))
        scene = SceneGeometry.from_scenario(sc)
        builder = ObservationBuilder(kin, scene)
        rng = np.random.default_rng(0)
        tc = scene.conductor_index(sc.episodes[0].target_conductor)
        for _ in range(200):
            q = HOME_Q_RAD + rng.uniform(-1.5, 1.5, 6)
            obs, clear = builder.build(q, np.zeros(6), sc.episodes[0].target_xyz, tc)
            margin, obst = _reference(kin, scene, q, tc)
            np.testing.assert_allclose(clear.conductor_margin_m, margin, atol=1e-9)
            np.testing.assert_allclose(clear.obstacle_distance_m, obst, atol=1e-9)
            np.testing.assert_allclose(obs[SLICES["tip_xyz_m"]], kin.tip(q), atol=1e-12)
            assert np.all(np.isfinite(obs))
            assert np.all(np.abs(obs[SLICES["conductor_margin_m"]]) <= RANGE_M)
            vec = obs[SLICES["obstacle_vec_m"]].reshape(-1, 3)
            assert np.all(np.linalg.norm(vec, axis=1) <= RANGE_M + 1e-9)


def test_nearest_obstacle_vector_points_at_the_nearest_hazard():
    sc = default_scenario("paper")
    kin = Kinematics(RobotDescription(tool=sc.tool))
    builder = ObservationBuilder(kin, SceneGeometry.from_scenario(sc))
    obs, clear = builder.build(HOME_Q_RAD, np.zeros(6), np.zeros(3))
    vec = obs[SLICES["obstacle_vec_m"]].reshape(-1, 3)
    dist = clear.obstacle_distance_m
    radii = np.array([c.radius_m for c in kin.capsules])
    # |vector| is the axis-to-axis distance: surface distance plus both radii (hazard radius >= 0).
    assert np.all(np.linalg.norm(vec, axis=1)[dist < 1.0] >= dist[dist < 1.0] + radii[dist < 1.0] - 1e-9)


def test_native_and_vm_evaluations_agree():
    sc = default_scenario("liveline")
    kin = Kinematics(RobotDescription(tool=sc.tool))
    scene = SceneGeometry.from_scenario(sc)
    fn = _build_function(kin.symbolic, scene.n_conductors, len(scene.obstacle_names))
    vm, native = CompiledFunction(fn, compile_native=False), CompiledFunction(fn)
    haz = np.concatenate([scene.hazard_segments_m.reshape(-1, 6), scene.hazard_radii_m[:, None]], axis=1).ravel()
    rng = np.random.default_rng(1)
    for _ in range(50):
        args = (
            rng.uniform(-3, 3, 6),
            kin.tool_params,
            rng.normal(size=6),
            rng.normal(size=3),
            haz,
            np.eye(3)[0],
            [0.65],
        )
        for a, b in zip(vm(*args), native(*args)):
            np.testing.assert_allclose(a, b, atol=1e-12)


def test_builders_sharing_a_compiled_function_do_not_mix_scenes():
    sc = default_scenario("liveline")
    kin = Kinematics(RobotDescription(tool=sc.tool))
    scene = SceneGeometry.from_scenario(sc)
    a = ObservationBuilder(kin, scene)
    b = ObservationBuilder(kin, scene.shifted(np.full((3, 3), 0.2)))
    first, _ = a.build(HOME_Q_RAD, np.zeros(6), np.zeros(3), 0)
    b.build(HOME_Q_RAD, np.zeros(6), np.zeros(3), 1)
    again, _ = a.build(HOME_Q_RAD, np.zeros(6), np.zeros(3), 0)
    np.testing.assert_array_equal(first, again)


def test_a_builder_moved_to_another_scene_of_the_same_shape_sees_the_new_one():
    # The compiled function is shared by scene shape; a builder that bound it last must bind again
    # after set_scene, or it would keep measuring the old scene's hazards.
    sc = default_scenario("liveline")
    kin = Kinematics(RobotDescription(tool=sc.tool))
    scene = SceneGeometry.from_scenario(sc)
    moved = scene.shifted(np.full((3, 3), 0.2))
    a = ObservationBuilder(kin, scene)
    a.build(HOME_Q_RAD, np.zeros(6), np.zeros(3), 0)
    a.set_scene(moved)
    a.set_scene(moved)  # twice, with no build between (a scene revisited at once)
    ObservationBuilder(kin, scene)  # and another builder made meanwhile
    after, _ = a.build(HOME_Q_RAD, np.zeros(6), np.zeros(3), 0)
    fresh, _ = ObservationBuilder(kin, moved).build(HOME_Q_RAD, np.zeros(6), np.zeros(3), 0)
    np.testing.assert_array_equal(after, fresh)


def test_builders_in_two_threads_do_not_mix_their_inputs():
    # The arm's clock thread and the controller share the compiled function in in-process runs.
    import threading

    sc = default_scenario("liveline")
    kin = Kinematics(RobotDescription(tool=sc.tool))
    scene = SceneGeometry.from_scenario(sc)
    builders = [ObservationBuilder(kin, scene), ObservationBuilder(kin, scene.shifted(np.full((3, 3), 0.2)))]
    qs = [HOME_Q_RAD, HOME_Q_RAD + 0.3]
    expected = [b.build(q, np.zeros(6), np.zeros(3), 0)[0] for b, q in zip(builders, qs)]
    bad = []

    def run(i: int) -> None:
        for _ in range(3000):
            got, _ = builders[i].build(qs[i], np.zeros(6), np.zeros(3), 0)
            if not np.array_equal(got, expected[i]):
                bad.append(i)
                return

    threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not bad
