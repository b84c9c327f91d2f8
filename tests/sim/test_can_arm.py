"""The simulated arm over python-can's virtual bus, driven by a minimal master built from the real
canopen stack (NMT, SDO) and the protected cyclic frames."""

import threading
import time

import canopen
import numpy as np
import pytest

from hotstick.core import cia402
from hotstick.core.can_frames import (
    COMMAND_BASE,
    FEEDBACK_BASE,
    E2EReceiver,
    FrameError,
    counts_to_rad,
    pack_command,
    protect,
    rad_to_counts,
    unpack_feedback,
)
from hotstick.sim.can_arm import EDS_PATH, NODE_IDS, SYNC_COB, SimulatedArm
from hotstick.sim.episodes import default_scenario

SC = default_scenario("liveline")


class Master:
    def __init__(self, channel: str) -> None:
        self.net = canopen.Network()
        self.net.connect(interface="virtual", channel=channel)
        self.nodes = {i: self.net.add_node(i, str(EDS_PATH)) for i in NODE_IDS}
        self.rx = {i: E2EReceiver(FEEDBACK_BASE + i) for i in NODE_IDS}
        self.feedback: dict[int, tuple[int, int]] = {}
        self.counter = {i: 0 for i in NODE_IDS}
        self.got = threading.Event()
        self.syncs = 0
        """SYNCs sent so far."""
        for i in NODE_IDS:
            self.net.subscribe(FEEDBACK_BASE + i, self._on_feedback)

    def _on_feedback(self, cob, data, ts):
        i = cob - FEEDBACK_BASE
        c = self.rx[i].check(bytes(data))
        if c.error in (FrameError.OK, FrameError.LOST):
            self.feedback[i] = unpack_feedback(c.payload)
            if len(self.feedback) == len(NODE_IDS):
                self.got.set()

    def command(self, i: int, controlword: int, target_counts: int, corrupt: bool = False) -> None:
        cob = COMMAND_BASE + i
        frame = bytearray(protect(pack_command(controlword, target_counts), self.counter[i], cob))
        if corrupt:
            frame[3] ^= 0x10
        self.net.send_message(cob, bytes(frame))
        self.counter[i] += 1

    def cycle(self, commands: dict[int, tuple[int, int]]) -> dict[int, tuple[int, int]]:
        for i, (cw, tgt) in commands.items():
            self.command(i, cw, tgt)
        time.sleep(0.001)  # the virtual bus delivers in another thread: let the commands land first
        self.feedback.clear()
        self.got.clear()
        self.net.send_message(SYNC_COB, b"")
        self.syncs += 1
        assert self.got.wait(1.0), "no feedback after SYNC"
        return dict(self.feedback)

    def close(self) -> None:
        self.net.disconnect()


def _eventually(condition, timeout_s: float = 2.0) -> bool:
    """Whether `condition()` holds within `timeout_s` (the virtual bus delivers in another thread)."""
    end = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > end:
            return False
        time.sleep(0.001)
    return True


def _operational(master) -> dict[int, int]:
    """NMT start every drive; the measured positions (counts) of one cycle."""
    for node in master.nodes.values():
        node.nmt.state = "OPERATIONAL"
    time.sleep(0.05)
    fb = master.cycle({})
    return {i: fb[i][1] for i in NODE_IDS}


def _enable(master, q0) -> dict[int, tuple[int, int]]:
    """The CiA 402 enable sequence, first command equal to the measured position."""
    for cw in (cia402.SHUTDOWN, cia402.SWITCH_ON, cia402.ENABLE_OPERATION):
        fb = master.cycle({i: (cw, q0[i]) for i in NODE_IDS})
    return fb


@pytest.fixture
def rig(request):
    channel = f"test-{request.node.name}"
    arm = SimulatedArm(SC, SC.episodes[0].q0_rad, channel=channel)
    master = Master(channel)
    yield arm, master
    master.close()
    arm.close()
    arm.close()  # safe twice


def test_identity_over_sdo_and_enable_sequence(rig):
    arm, master = rig
    assert master.nodes[3].sdo[0x1018][2].raw == 0x402
    assert master.nodes[3].sdo[0x6060].raw == cia402.MODE_CYCLIC_SYNC_POSITION
    q0 = _operational(master)
    fb = _enable(master, q0)
    assert all(cia402.state_of(fb[i][0]) == cia402.State.OPERATION_ENABLED for i in NODE_IDS)

    # Move the wrist 3 joint (node 6) by 0.1 rad over 200 cycles; the others hold.
    start = q0[6]
    for k in range(1, 201):
        target = start + rad_to_counts(0.1 * k / 200)
        fb = master.cycle({i: (cia402.ENABLE_OPERATION, target if i == 6 else q0[i]) for i in NODE_IDS})
    for _ in range(100):
        fb = master.cycle({i: (cia402.ENABLE_OPERATION, target if i == 6 else q0[i]) for i in NODE_IDS})
    assert abs(counts_to_rad(fb[6][1] - start) - 0.1) < 0.005
    assert abs(counts_to_rad(fb[1][1] - q0[1])) < 0.005
    assert arm.drives[5].counters.frames_rejected == 0


def test_a_corrupted_frame_is_detected_and_never_used(rig):
    arm, master = rig
    q0 = _operational(master)
    fb = _enable(master, q0)
    # A corrupted frame commanding a 0.5 rad jump: rejected, the joint does not move.
    master.command(2, cia402.ENABLE_OPERATION, q0[2] + rad_to_counts(0.5), corrupt=True)
    time.sleep(0.01)
    for _ in range(20):
        fb = master.cycle({})
    assert arm.drives[1].counters.frames_rejected == 1
    assert abs(counts_to_rad(fb[2][1] - q0[2])) < 1e-3
    assert np.isfinite(arm.physics.data.qpos).all()


def test_controller_silence_quick_stops_every_drive_with_an_emcy(rig):
    arm, master = rig
    q0 = _operational(master)
    emcy: list[int] = []
    master.net.subscribe(0x81, lambda cob, data, ts: emcy.append(int.from_bytes(data[:2], "little")))
    fb = _enable(master, q0)
    master.net.send_message(0x700 + 0x7F, bytes([0x05]))  # one controller heartbeat, then silence
    time.sleep(0.05)
    # SYNC only: the controller's heartbeat has gone quiet. In lockstep the consumer counts the
    # drives' cycles, so the wall time the loop takes does not matter.
    states, enabled_cycles = [], 0
    for _ in range(200):
        fb = master.cycle({})
        states.append({cia402.state_of(fb[i][0]) for i in NODE_IDS})
        enabled_cycles += cia402.State.OPERATION_ENABLED in states[-1]
    assert all(cia402.state_of(fb[i][0]) == cia402.State.SWITCH_ON_DISABLED for i in NODE_IDS)
    # Operation stays enabled for the consumer time after the heartbeat (0.15 s: 75 cycles of 2 ms), no longer.
    consumer_cycles = round(arm.consumer_timeout_s / arm.cycle_s)
    assert consumer_cycles - 1 <= enabled_cycles <= consumer_cycles + 1
    time.sleep(0.05)
    assert 0x8130 in emcy
    assert all(0x8130 in d.counters.emcy for d in arm.drives)


def test_a_joint_that_cannot_follow_faults_at_the_following_window_and_holds(rig):
    # A joint that falls behind its setpoints (blocked by a contact, or asked for more than it can do)
    # must not chase them at full speed once free: past 0x6065 the drive faults and holds instead.
    arm, master = rig
    q0 = _operational(master)
    _enable(master, q0)
    drive = arm.drives[1]
    assert 0.1 < drive.following_window_rad < 0.2  # a few degrees, above normal tracking lag
    speed = 2.0 * 2.0944  # twice the shoulder-lift joint's limit, in rad/s
    worst_lag, fb = 0.0, None
    for k in range(1, 151):
        target = q0[2] + rad_to_counts(speed * arm.cycle_s * k)
        fb = master.cycle({i: (cia402.ENABLE_OPERATION, target if i == 2 else q0[i]) for i in NODE_IDS})
        if cia402.state_of(fb[2][0]) == cia402.State.OPERATION_ENABLED:
            worst_lag = max(worst_lag, counts_to_rad(target - fb[2][1]))
    assert cia402.state_of(fb[2][0]) == cia402.State.FAULT
    assert 0x8611 in drive.counters.emcy
    assert worst_lag <= drive.following_window_rad + speed * arm.cycle_s
    assert abs(arm.physics.data.qvel[1]) < 1e-2  # at rest, not chasing the setpoint


def test_settle_runs_the_drives_clock_until_a_faulted_joint_has_stopped(rig):
    arm, master = rig
    q0 = _operational(master)
    _enable(master, q0)
    for k in range(1, 101):  # the wrist 3 joint up to ~1.5 rad/s
        target = q0[6] + rad_to_counts(0.5 * 1.5 * (k / 100) ** 2 * 100 * arm.cycle_s)
        master.cycle({i: (cia402.ENABLE_OPERATION, target if i == 6 else q0[i]) for i in NODE_IDS})
    assert abs(arm.physics.data.qvel[5]) > 0.5
    arm.drives[5].fault(0x8611)
    steps = arm.physics_steps
    assert arm.settle(1.0)
    assert arm.physics_steps > steps and np.abs(arm.physics.data.qvel[:6]).max() < 1e-2


def test_realtime_drives_run_one_cycle_per_sync_and_their_own_clock_without_it(request):
    # Synchronous RPDOs (EDS 0x1400 sub 2 = 1): a SYNC starts the drives' cycle with the targets
    # received before it, whatever the phase of their own clock; without SYNC that clock runs on.
    channel = f"test-{request.node.name}"
    period = 0.05
    with SimulatedArm(SC, SC.episodes[0].q0_rad, channel=channel, cycle_s=period, mode="realtime") as arm:
        master = Master(channel)
        try:
            q0 = _operational(master)
            _enable(master, q0)
            # The feedback a cycle waits for may be a free-running cycle's, sent while its SYNC was on
            # the way: count from when the drives have taken every SYNC sent.
            assert _eventually(lambda: arm.synced_cycles == master.syncs)
            c0, s0 = arm.cycles, arm.synced_cycles
            target = q0[6]
            for _ in range(60):  # SYNCs far faster than the drives' own period
                target += rad_to_counts(0.002)
                fb = master.cycle({i: (cia402.ENABLE_OPERATION, target if i == 6 else q0[i]) for i in NODE_IDS})
            # One cycle per SYNC (the old drive clock ran one per period, whatever the SYNCs did).
            assert _eventually(lambda: arm.synced_cycles == master.syncs)
            assert arm.synced_cycles - s0 == 60 and arm.cycles - c0 >= 60
            assert abs(counts_to_rad(fb[6][1] - target)) < 0.01
            # A command no SYNC follows: the drives' clock goes on, holding the last latched target.
            before, free = arm.cycles, arm.free_cycles
            master.command(6, cia402.ENABLE_OPERATION, target + rad_to_counts(0.2))
            time.sleep(8 * period)  # the controller falls silent: no SYNC
            assert arm.cycles > before
            # Settled on the last latched target (the ramp's lag is gone), not moving to the new one.
            assert abs(float(arm.physics.data.qpos[5]) - counts_to_rad(target)) < 2e-3
            fb = master.cycle({})
            assert counts_to_rad(fb[6][1] - target) > 0.01  # the SYNC latched it
            # The silent cycles are counted as free once the SYNC stream resumes (not the SYNC's own).
            assert 1 <= arm.free_cycles - free <= arm.cycles - before - 1
        finally:
            master.close()


def _pressing_configuration():
    """Joint positions with the tool pressed on its target conductor, from the task: the scripted
    reach to the default episode's target, run with the target moved 0.3 m along the line."""
    from hotstick.sim.episodes import FixedEpisode
    from hotstick.sim.task import NO_RANDOMIZATION, TaskConfig, make_env
    from tests.sim.test_task import pressing_episode

    scenario, reach = pressing_episode()
    env = make_env(FixedEpisode(scenario, 0), TaskConfig(sim2real=NO_RANDOMIZATION))
    ts = env.reset()
    while not env.task.line_contact:
        ts = env.step(reach(ts.observation["observation"]))
    return env.physics.data.qpos[:6].copy(), env.task.clearances.tip_xyz_m.copy(), scenario.episodes[0].target_xyz


def test_the_tool_on_its_line_counts_only_short_of_the_target():
    q, tip, elsewhere = _pressing_configuration()
    counts = {}
    for name, target in (("at the target", tip), ("short of it", elsewhere)):
        with SimulatedArm(SC, q, channel=f"line-{name}") as arm:
            arm.set_target_conductor(SC.episodes[0].target_conductor, target)
            for _ in range(5):  # the drives not enabled: the brakes hold the arm where it is
                arm.step()
            assert arm.collisions == 0  # the tool on its own conductor is allowed
            counts[name] = arm.line_contact_steps
    assert counts["at the target"] == 0 and counts["short of it"] == 5 * arm.substeps


def test_a_second_master_reads_the_live_state_and_drives_the_state_machine_over_sdo(request):
    # canopen's own CiA 402 node, with only the shipped EDS: no PDO set up, so its statusword,
    # controlword and modes go over SDO. What it reads must be what the drive is.
    channel = f"test-{request.node.name}"
    with SimulatedArm(SC, SC.episodes[0].q0_rad, channel=channel) as arm:
        net = canopen.Network()
        net.connect(interface="virtual", channel=channel)
        try:
            nodes = {i: net.add_node(canopen.BaseNode402(i, str(EDS_PATH))) for i in NODE_IDS}
            n3 = nodes[3]
            assert n3.sdo[0x1017].raw == 100  # the period the drives' heartbeats are produced at
            assert n3.sdo[0x6041].raw & 0x4F == 0x40  # switch on disabled: bit 6
            assert n3.state == "SWITCH ON DISABLED"
            assert n3.sdo[0x6061].raw == cia402.MODE_CYCLIC_SYNC_POSITION
            assert n3.sdo[0x603F].raw == 0 and n3.sdo[0x1001].raw == 0
            for node in nodes.values():
                node.state = "OPERATION ENABLED"  # shutdown, switch on, enable: SDO writes to 0x6040
            assert all(d.state == cia402.State.OPERATION_ENABLED for d in arm.drives)
            assert all(node.sdo[0x6041].raw & 0x6F == 0x27 for node in nodes.values())
            for i, node in nodes.items():
                q = counts_to_rad(node.sdo[0x6064].raw)
                assert abs(q - SC.episodes[0].q0_rad[i - 1]) < 1e-3
                assert abs(counts_to_rad(node.sdo[0x606C].raw)) < 1e-2

            # A joint that faults shows it in every object a diagnostic master reads.
            arm.drives[2].fault(0x8611)
            assert n3.state == "FAULT"
            assert n3.sdo[0x603F].raw == 0x8611 and n3.sdo[0x1001].raw & 0x01
            assert n3.sdo[0x1003][0].raw == 1 and n3.sdo[0x1003][1].raw == 0x8611
            n3.sdo[0x1003][0].raw = 0  # clearing the history
            assert n3.sdo[0x1003][0].raw == 0
            n3.sdo[0x6040].raw = cia402.FAULT_RESET
            assert n3.state == "SWITCH ON DISABLED" and n3.sdo[0x603F].raw == 0

            # Modes of operation written over SDO: shown in 0x6061, and only cyclic synchronous
            # position takes targets.
            n3.sdo[0x6060].raw = 1
            assert n3.sdo[0x6061].raw == 1
            n3.sdo[0x6060].raw = cia402.MODE_CYCLIC_SYNC_POSITION
            assert n3.sdo[0x6061].raw == cia402.MODE_CYCLIC_SYNC_POSITION
            n3.sdo[0x1017].raw = 50
            assert n3.sdo[0x1017].raw == 50
        finally:
            net.disconnect()


def test_on_can_fd_the_object_dictionary_maps_the_16_byte_feedback(request):
    # A second master reads the PDO set-up over SDO: on FD, TPDO1 maps the 16 bytes the drive sends
    # and TPDO2 is marked not valid; on classic CAN, the EDS's 8-byte mappings.
    from hotstick.core.can_frames import VELOCITY_BASE, BusConfig

    for fd in (True, False):
        channel = f"test-{request.node.name}-{fd}"
        bus = BusConfig(1_000_000, 5_000_000 if fd else None)
        with SimulatedArm(SC, SC.episodes[0].q0_rad, channel=channel, bus=bus):
            net = canopen.Network()
            net.connect(interface="virtual", channel=channel)
            try:
                node = net.add_node(2, str(EDS_PATH))
                n = node.sdo[0x1A00][0].raw
                entries = [node.sdo[0x1A00][k].raw for k in range(1, n + 1)]
                bits = sum(e & 0xFF for e in entries)
                valid = not node.sdo[0x1801][1].raw >> 31
                assert node.sdo[0x1801][1].raw & 0x7FF == VELOCITY_BASE + 2
            finally:
                net.disconnect()
        objects = [e >> 16 for e in entries]
        if fd:
            assert bits == 128 and not valid
            assert objects == [0x6041, 0x6064, 0x606C, 0x603F, 0x0006, 0x2011, 0x2012]
        else:
            assert bits == 64 and valid and objects == [0x6041, 0x6064, 0x2011, 0x2012]
