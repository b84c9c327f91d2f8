"""The simulated arm: six CiA 402 drives (node ids 1-6) on a python-can bus, MuJoCo physics behind them.

Each drive is a `canopen.LocalNode` with the object dictionary of the shipped EDS
(`core/assets/hotstick_cia402_drive.eds`): NMT slave, heartbeat producer, SDO server, EMCY producer.
The cyclic frames are the protected frames of `core.can_frames` (classic, or CAN FD with one 16-byte
feedback frame per drive), checked on arrival (CRC, length and alive counter): a frame that fails
is counted and never used. Drives run the CiA 402 state machine
of `core.cia402` in cyclic synchronous position mode: while operation is enabled, a position loop
(feed-forward of the setpoint's rate plus a proportional correction) drives the joint's velocity
servo in MuJoCo. Each SYNC advances the physics by one cycle toward the targets received before it
(synchronous RPDOs), then every drive sends its feedback frames: the state at the end of the cycle
the SYNC began. In lockstep that is all; in realtime the drives also have their own clock, which
runs the cycle when no SYNC comes within `SYNC_GRACE` periods (a late or silent controller).

Faults: following error beyond 0x6065 and a joint at its position limit put the drive in FAULT with
an EMCY; missing controller heartbeats for longer than 0x1016 make every drive quick-stop (abort
connection) with an EMCY, the time counted on the drives' clock (the physics' in lockstep); quick
stop ramps to rest at 0x6085 and ends in SWITCH ON DISABLED.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field

import can
import canopen
import numpy as np
from dm_control import mujoco

from hotstick.core import cia402
from hotstick.core.can_frames import (
    COMMAND_BASE,
    CONTROLLER_NODE_ID,
    EDS_PATH,
    FEEDBACK_BASE,
    NODE_IDS,
    SYNC_COB,
    VELOCITY_BASE,
    BusConfig,
    E2EReceiver,
    FrameError,
    counts_to_rad,
    pack_feedback,
    pack_feedback_fd,
    pack_velocity,
    protect,
    rad_to_counts,
    unpack_command,
)
from hotstick.core.robot import DQ_MAX_RAD_S, DRIVE_POSITION_GAIN_PER_S, N_JOINTS, Q_MAX_RAD, Q_MIN_RAD
from hotstick.core.scenario import Scenario
from hotstick.sim.mjcf import build_mjcf

EMCY_FOLLOWING_ERROR = 0x8611
EMCY_POSITION_LIMIT = 0x8612  # "software position limit" (manufacturer use of the 0x86xx range)
EMCY_HEARTBEAT = 0x8130
REST_RAD_S = 1e-2
"""Every joint slower than this: the arm is at rest (reports, fault reaction times, settling)."""
EMCY_HISTORY = 4
"""Entries of the pre-defined error field (0x1003): the drive's last EMCY codes, newest first."""
FD_FEEDBACK_MAPPING = (0x60410010, 0x60640020, 0x606C0020, 0x603F0010, 0x00060010, 0x20110008, 0x20120008)
"""TPDO1's mapping on CAN FD (0x1A00 sub 1-7): statusword, position, velocity, error code, 16 reserved
bits (dummy UNSIGNED16), alive counter, CRC: the 16 bytes of `core.can_frames.pack_feedback_fd`."""
DRIVE_HEARTBEAT_MS = 100
"""The drives' producer heartbeat time (0x1017) unless told otherwise."""
SYNC_GRACE = 1.5
"""Realtime: periods the drives wait for a SYNC before their own clock starts the cycle."""


@dataclass
class DriveCounters:
    frames_ok: int = 0
    frames_rejected: int = 0
    frames_lost: int = 0
    emcy: list[int] = field(default_factory=list)


class Drive:
    """One joint's CiA 402 logic; the arm owns the physics and the bus."""

    def __init__(self, joint: int, node: canopen.LocalNode) -> None:
        self.joint, self.node = joint, node
        self.state = cia402.State.SWITCH_ON_DISABLED
        self.rx = E2EReceiver(COMMAND_BASE + node.id)
        self.target_counts: int | None = None
        self.pending: tuple[int, int] | None = None
        """The last valid command frame's (controlword, target), until the next SYNC latches it."""
        self.prev_target_counts: int | None = None
        self.counters = DriveCounters()
        self.error_code = 0
        self.tx_counter = [0, 0]
        od = node.object_dictionary
        self.following_window_rad = counts_to_rad(od[0x6065].default)
        self.quick_stop_decel = counts_to_rad(od[0x6085].default)  # rad/s^2
        self.limit_flag = False
        self.emcy_history_from = 0
        """EMCY codes before this index are cleared from the pre-defined error field (0x1003)."""
        self.mode = int(od[0x6060].default)
        """Modes of operation (0x6060, shown in 0x6061): only cyclic synchronous position (8) moves."""

    def apply_controlword(self, controlword: int, q_rad: float) -> None:
        """A controlword takes effect: the CiA 402 transition, holding the position on enabling."""
        before = self.state
        self.state = cia402.next_state(self.state, controlword)
        if self.state == cia402.State.OPERATION_ENABLED:
            if before != cia402.State.OPERATION_ENABLED:
                self.prev_target_counts = rad_to_counts(q_rad)  # no jump on enabling
                self.target_counts = self.prev_target_counts  # hold until a target arrives
        else:
            self.target_counts = None
        if before == cia402.State.FAULT and self.state != cia402.State.FAULT:
            self.error_code = 0  # a fault reset clears 0x603F
        self.node.data_store.setdefault(0x6040, {})[0] = controlword.to_bytes(2, "little")

    def error_register(self) -> int:
        """0x1001: bit 0 (generic error) while the drive is in FAULT."""
        return 0x01 if self.state in (cia402.State.FAULT, cia402.State.FAULT_REACTION_ACTIVE) else 0x00

    def on_command(self, data: bytes) -> None:
        got = self.rx.check(bytes(data))
        if not got.usable:
            self.counters.frames_rejected += 1
            return
        if got.error == FrameError.LOST:
            self.counters.frames_lost += got.lost
        self.counters.frames_ok += 1
        self.pending = unpack_command(got.payload)

    def latch(self, q_rad: float) -> None:
        """At SYNC: the last command received takes effect (a synchronous RPDO, transmission type 1);
        a command that no SYNC follows never does."""
        if self.pending is None:
            return
        (controlword, target), self.pending = self.pending, None
        self.apply_controlword(controlword, q_rad)
        if self.state == cia402.State.OPERATION_ENABLED and self.mode == cia402.MODE_CYCLIC_SYNC_POSITION:
            self.target_counts = target

    def fault(self, code: int) -> None:
        if self.state != cia402.State.FAULT:
            self.state = cia402.State.FAULT
            self.error_code = code
            self.counters.emcy.append(code)
            self.node.emcy.send(code, 0x01)

    def quick_stop(self, code: int) -> None:
        if self.state == cia402.State.OPERATION_ENABLED:
            self.state = cia402.State.QUICK_STOP_ACTIVE
            self.counters.emcy.append(code)
            self.node.emcy.send(code, 0x01)

    def velocity_command(self, q: float, dq: float, cycle_s: float, frac: float = 1.0, new_cycle: bool = True) -> float:
        """The velocity servo's input for one physics step at fraction `frac` of the cycle."""
        j = self.joint
        dt = cycle_s
        if self.state == cia402.State.OPERATION_ENABLED and self.target_counts is not None:
            target = counts_to_rad(self.target_counts)
            prev = counts_to_rad(self.prev_target_counts if self.prev_target_counts is not None else self.target_counts)
            if frac >= 1.0:
                self.prev_target_counts = self.target_counts
            setpoint = prev + frac * (target - prev)
            if abs(setpoint - q) > self.following_window_rad:
                self.fault(EMCY_FOLLOWING_ERROR)
                return 0.0
            v = (target - prev) / dt + DRIVE_POSITION_GAIN_PER_S * (setpoint - q)
            return float(np.clip(v, -DQ_MAX_RAD_S[j], DQ_MAX_RAD_S[j]))
        if self.state == cia402.State.QUICK_STOP_ACTIVE:
            step = self.quick_stop_decel * dt * (1.0 if new_cycle else 0.0)
            v = 0.0 if abs(dq) <= max(step, 1e-9) else dq - math.copysign(step, dq)
            if v == 0.0:
                self.state = cia402.State.SWITCH_ON_DISABLED  # quick stop option code 2
            return v
        return 0.0  # not enabled: the brake holds the joint

    def statusword(self) -> int:
        return cia402.statusword(self.state, limit=self.limit_flag)


class SimulatedArm:
    """Six drives and the physics; a context manager (the bus is shut down on exit, safely twice)."""

    def __init__(
        self,
        scenario: Scenario,
        q0_rad: np.ndarray,
        *,
        interface: str = "virtual",
        channel: str = "hotstick",
        bus: BusConfig | None = None,
        cycle_s: float = 0.002,
        heartbeat_ms: int = DRIVE_HEARTBEAT_MS,
        consumer_timeout_ms: int = 150,
        mode: str = "lockstep",
        bus_options: dict | None = None,
    ) -> None:
        if mode not in ("lockstep", "realtime"):
            raise ValueError(f"mode must be 'lockstep' or 'realtime', not {mode!r}")
        self.mode = mode
        self._tamper: dict[int, list] = {}
        self._held: tuple[int, bytes] | None = None
        self.late_cycles = 0
        """Realtime: free-running physics cycles that started more than one cycle after their time."""
        self.synced_cycles = 0
        """Realtime: cycles started by a SYNC (the rest free-ran on the drives' own clock)."""
        self.free_cycles = 0
        """Realtime: cycles the drives' own clock started in a gap of the SYNC stream (counted when
        the next SYNC arrives: the free-running before the first and after the last are not)."""
        self._gap_cycles = 0
        self._last_step_s = time.perf_counter()
        self._free_running = True
        self.physics = mujoco.Physics.from_xml_string(build_mjcf(scenario))
        self.substeps = round(cycle_s / self.physics.timestep())
        if self.substeps < 1 or abs(self.substeps * self.physics.timestep() - cycle_s) > 1e-9:
            raise ValueError(
                f"cycle_s = {cycle_s}: must be a whole number of {self.physics.timestep()} s physics steps"
            )
        self.physics.data.qpos[:N_JOINTS] = q0_rad
        self.physics.forward()
        self.cycle_s = cycle_s
        # Independent counts of what the physics did, for the report's invariants.
        from hotstick.core.kinematics import Kinematics
        from hotstick.core.observation import ObservationBuilder
        from hotstick.core.robot import RobotDescription
        from hotstick.core.scene import SceneGeometry

        self._scene = SceneGeometry.from_scenario(scenario)
        self._truth = ObservationBuilder(Kinematics(RobotDescription(tool=scenario.tool)), self._scene)
        self.target_conductor = -1
        self._target_name: str | None = None
        self._target_xyz: np.ndarray | None = None
        self._tolerance_m = 0.05
        names = [self.physics.model.id2name(i, "geom") or "" for i in range(self.physics.model.ngeom)]
        arm = {"shoulder", "upper_arm", "elbow", "forearm", "wrist_1", "wrist_2", "wrist_3"}
        self._robot_geom = np.array([n in arm or n == "tool" for n in names])
        self._tool_geom = np.array([n == "tool" for n in names])
        self._conductor_names = names
        self.clearance_violations = 0
        self.collisions = 0
        self.first_collision: tuple[int, str, str] | None = None
        self.line_contact_steps = 0
        """Physics steps with the tool on its target conductor short of the target (allowed; an arm held
        there lags its setpoints)."""
        self.limit_violations = 0
        self.min_margin_m = float("inf")
        self.physics_steps = 0
        self.bus = bus or BusConfig()
        self.network = canopen.Network()
        self.network.connect(
            interface=interface, channel=channel, **{**self.bus.python_can_options(), **(bus_options or {})}
        )
        self.drives: list[Drive] = []
        for j, node_id in enumerate(NODE_IDS):
            node = canopen.LocalNode(node_id, str(EDS_PATH))
            self.network.add_node(node)
            node.nmt.state = "PRE-OPERATIONAL"
            self.drives.append(Drive(j, node))
            self.network.subscribe(COMMAND_BASE + node_id, self._on_command)
        self.network.subscribe(SYNC_COB, self._on_sync)
        self.network.subscribe(0x700 + CONTROLLER_NODE_ID, self._on_controller_heartbeat)
        self._lock = threading.Lock()
        self.consumer_timeout_s = consumer_timeout_ms / 1000.0
        self._last_controller_heartbeat: float | None = None
        self.cycles = 0
        self.speed_trace: list[tuple[float, float]] = []
        """(physics time s, fastest joint's |velocity| rad/s) at the end of every cycle: when the arm
        came to rest after a fault, on the physics rather than on the controller's setpoints."""
        for d in self.drives:
            if self.bus.fd:  # the object dictionary says what is on the wire (the EDS's comments)
                store = d.node.data_store
                mapping = store.setdefault(0x1A00, {})
                for sub, entry in enumerate(FD_FEEDBACK_MAPPING, 1):
                    mapping[sub] = entry.to_bytes(4, "little")
                mapping[0] = bytes([len(FD_FEEDBACK_MAPPING)])
                cob = store.setdefault(0x1801, {})
                cob[1] = ((1 << 31) | (VELOCITY_BASE + d.node.id)).to_bytes(4, "little")  # not valid: not sent
            d.node.nmt.start_heartbeat(heartbeat_ms)
            d.node.data_store.setdefault(0x1017, {})[0] = heartbeat_ms.to_bytes(2, "little")
            # The object dictionary is the drive's live state, for any master reading it over SDO.
            d.node.add_read_callback(lambda index, subindex, od, d=d: self._od_read(d, index, subindex))
            d.node.add_write_callback(
                lambda index, subindex, od, data, d=d: self._od_write(d, index, subindex, od, data)
            )
        self._closed = False
        # The heartbeat consumer counts the drives' time. In realtime that is the wall clock, on a
        # thread of its own as in a drive, so a silent controller is caught whatever else runs. In
        # lockstep the drives' time is the physics', which moves only with their cycles (a SYNC, or
        # `advance` for a controller that fell silent): checked at each cycle, a loaded machine's
        # scheduling can neither trip it nor hide a missed beat.
        self._watchdog: threading.Thread | None = None
        if mode == "realtime":
            self._watchdog = threading.Thread(target=self._watch, name="drive-heartbeat-consumer", daemon=True)
            self._watchdog.start()
        self._clock: threading.Thread | None = None
        if mode == "realtime":
            # The physics runs on the wall clock. Synchronous PDOs (transmission type 1 in the EDS):
            # each SYNC starts a drive cycle with the targets received before it, so the drives'
            # cycle is locked to the controller's; when no SYNC comes, their own clock runs it.
            self._last_step_s = time.perf_counter()  # the build above takes a while: the clock starts now
            self._clock = threading.Thread(target=self._run_clock, name="drive-clock", daemon=True)
            self._clock.start()

    def _run_clock(self) -> None:
        """Realtime: the drives' own clock. A cycle is due one period after the last (SYNC_GRACE
        periods after a SYNC-started one, so a SYNC that is merely late still starts its cycle); a
        drive without SYNC keeps cycling, holding its last target, as its heartbeat consumer and
        quick stop need."""
        while not self._closed:
            with self._lock:
                if self._closed:
                    return
                due = self._last_step_s + self.cycle_s * (1.0 if self._free_running else SYNC_GRACE)
                now = time.perf_counter()
                if now >= due:
                    if now - due > self.cycle_s:
                        self.late_cycles += 1
                        due = now  # do not try to catch up a backlog
                    self.step()
                    self._last_step_s, self._free_running = due, True
                    self._gap_cycles += 1
                    continue
            time.sleep(min(due - now, self.cycle_s / 4))

    def _watch(self) -> None:
        """Realtime: the heartbeat consumer on the wall clock."""
        while not self._closed:
            time.sleep(0.005)
            if self._heartbeat_lost(time.monotonic()):
                with self._lock:
                    self._abort_connection()

    def _heartbeat_lost(self, now_s: float) -> bool:
        """The controller's last heartbeat is older than the consumer time on the drives' clock
        (`now_s`, on the heartbeat's clock)."""
        hb = self._last_controller_heartbeat
        return hb is not None and now_s - hb > self.consumer_timeout_s + 1e-9

    def _abort_connection(self) -> None:
        for d in self.drives:
            d.quick_stop(EMCY_HEARTBEAT)

    # -- the object dictionary over SDO (python-can's notifier thread) ---------------------------
    def _od_read(self, d: Drive, index: int, subindex: int) -> int | None:
        """The live value of an object a master reads, or None for the stored one."""
        with self._lock:
            j = d.joint
            if index == 0x6041:
                return d.statusword()
            if index == 0x6061:
                return d.mode
            if index == 0x6064:
                return rad_to_counts(float(self.physics.data.qpos[j]))
            if index == 0x606C:
                return rad_to_counts(float(self.physics.data.qvel[j]))
            if index == 0x603F:
                return d.error_code
            if index == 0x1001:
                return d.error_register()
            if index == 0x1003:
                history = d.counters.emcy[d.emcy_history_from :][::-1][:EMCY_HISTORY]  # newest first
                return len(history) if subindex == 0 else (history[subindex - 1] if subindex <= len(history) else 0)
        return None

    def _od_write(self, d: Drive, index: int, subindex: int, od, data: bytes) -> None:
        """A controlword or a mode written over SDO acts, as on a real drive (CiA 402 allows both
        paths; the cyclic frames keep their alive counter and CRC)."""
        value = od.decode_raw(data)
        with self._lock:
            if index == 0x6040:
                d.apply_controlword(int(value), float(self.physics.data.qpos[d.joint]))
            elif index == 0x6060:
                d.mode = int(value)
                if d.mode != cia402.MODE_CYCLIC_SYNC_POSITION:
                    d.target_counts = d.prev_target_counts  # hold: only cyclic synchronous position moves
            elif index == 0x1017:
                d.node.nmt.start_heartbeat(int(value))  # takes effect at once; 0 stops it
            elif index == 0x1003 and subindex == 0 and int(value) == 0:
                d.emcy_history_from = len(d.counters.emcy)  # writing 0 clears the history (CiA 301)

    # -- bus callbacks (python-can's notifier thread) -------------------------------------------
    def _on_command(self, cob_id: int, data: bytearray, timestamp: float) -> None:
        d = self.drives[cob_id - COMMAND_BASE - 1]
        if d.node.nmt.state != "OPERATIONAL":
            return  # PDOs are only processed in OPERATIONAL
        with self._lock:
            d.on_command(bytes(data))

    def _on_controller_heartbeat(self, cob_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            lockstep = self.mode == "lockstep"
            self._last_controller_heartbeat = float(self.physics.data.time) if lockstep else time.monotonic()

    def _on_sync(self, cob_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            for d in self.drives:
                d.latch(float(self.physics.data.qpos[d.joint]))
            if self.mode == "realtime":
                # Counted before the step sends its feedback, so a master that has the feedback sees the count.
                if self.synced_cycles:
                    self.free_cycles += self._gap_cycles
                self._gap_cycles = 0
                self.synced_cycles += 1
            self.step()
            if self.mode == "realtime":
                self._last_step_s, self._free_running = time.perf_counter(), False

    # -- one cycle -------------------------------------------------------------------------------
    def step(self) -> None:
        """Apply the drives' commands, advance the physics one cycle, send every drive's feedback."""
        data = self.physics.data
        if self.mode == "lockstep" and self._heartbeat_lost(float(data.time)):
            self._abort_connection()
        for sub in range(self.substeps):
            # The drives' position loops run at the physics rate, the setpoint interpolated across the cycle.
            q, dq = data.qpos[:N_JOINTS], data.qvel[:N_JOINTS]
            frac = (sub + 1) / self.substeps
            ctrl = np.array(
                [
                    d.velocity_command(float(q[d.joint]), float(dq[d.joint]), self.cycle_s, frac, sub == 0)
                    for d in self.drives
                ]
            )
            data.ctrl[:] = ctrl
            self.physics.step()
            self._count()
        self.cycles += 1
        self.speed_trace.append((float(data.time), float(np.abs(data.qvel[:N_JOINTS]).max())))
        q, dq = data.qpos[:N_JOINTS], data.qvel[:N_JOINTS]
        for d in self.drives:
            j = d.joint
            at_limit = q[j] <= Q_MIN_RAD[j] + 1e-3 or q[j] >= Q_MAX_RAD[j] - 1e-3
            d.limit_flag = bool(at_limit)
            if at_limit and d.state == cia402.State.OPERATION_ENABLED:
                d.fault(EMCY_POSITION_LIMIT)
            position, velocity = rad_to_counts(float(q[j])), rad_to_counts(float(dq[j]))
            if self.bus.fd:  # one frame per drive: TPDO1 carries the velocity and the error code too
                self._send(d, FEEDBACK_BASE, 0, pack_feedback_fd(d.statusword(), position, velocity, d.error_code))
            else:
                self._send(d, FEEDBACK_BASE, 0, pack_feedback(d.statusword(), position))
                self._send(d, VELOCITY_BASE, 1, pack_velocity(velocity, d.error_code))

    def advance(self, seconds: float) -> None:
        """Lockstep: let the drives' own clock run for `seconds` of simulated time without a SYNC
        (after the controller fell silent, e.g. bus-off), so their quick stop can complete."""
        for _ in range(round(seconds / self.cycle_s)):
            with self._lock:
                self.step()

    def settle(self, max_s: float = 1.0, rest_rad_s: float = REST_RAD_S) -> bool:
        """Lockstep, after the controller's run: let the drives' own clock run (each holding its last
        target, a faulted one braking) until every joint is below `rest_rad_s`, at most `max_s`. The
        controller is done once its setpoints are at rest; a joint whose drive faulted may still be
        slowing then. Counting goes on meanwhile. Returns whether the arm came to rest."""
        for _ in range(round(max_s / self.cycle_s)):
            if np.abs(self.physics.data.qvel[:N_JOINTS]).max() < rest_rad_s:
                return True
            with self._lock:
                self.step()
        return bool(np.abs(self.physics.data.qvel[:N_JOINTS]).max() < rest_rad_s)

    def _count(self) -> None:
        data = self.physics.data
        q, dq = data.qpos[:N_JOINTS], data.qvel[:N_JOINTS]
        _, clear = self._truth.build(q, dq, np.zeros(3), self.target_conductor)
        m = clear.min_conductor_margin_m
        self.min_margin_m = min(self.min_margin_m, m)
        self.clearance_violations += int(m < 0.0)
        self.limit_violations += int(
            bool(np.any(q < Q_MIN_RAD) or np.any(q > Q_MAX_RAD) or np.any(np.abs(dq) > 1.05 * DQ_MAX_RAD_S))
        )
        n = data.ncon
        if n:
            g1, g2 = data.contact.geom1[:n], data.contact.geom2[:n]
            robot = self._robot_geom[g1] | self._robot_geom[g2]
            other_name = [self._conductor_names[b if self._robot_geom[a] else a] for a, b in zip(g1, g2)]
            tool_on_target = [
                (self._tool_geom[a] or self._tool_geom[b]) and nm == self._target_name
                for a, b, nm in zip(g1, g2, other_name)
            ]
            short = self._target_xyz is None or np.linalg.norm(clear.tip_xyz_m - self._target_xyz) > self._tolerance_m
            self.line_contact_steps += any(tool_on_target) and short
            hit = [k for k, (r, t) in enumerate(zip(robot, tool_on_target)) if r and not t]
            if hit:
                self.collisions += 1
                if self.first_collision is None:
                    a, b = int(g1[hit[0]]), int(g2[hit[0]])
                    self.first_collision = (self.physics_steps, self._conductor_names[a], self._conductor_names[b])
        self.physics_steps += 1

    def set_target_conductor(
        self, name: str | None, target_xyz: np.ndarray | None = None, tolerance_m: float = 0.05
    ) -> None:
        """The conductor the tool may touch (its contacts with it are not collisions); with the target
        point, its contacts farther than `tolerance_m` from it count in `line_contact_steps`."""
        self.target_conductor = self._scene.conductor_index(name)
        self._target_name = f"conductor/{name}" if name else None
        self._target_xyz = None if target_xyz is None else np.asarray(target_xyz, float)
        self._tolerance_m = float(tolerance_m)

    def tamper_feedback(self, node: int, kind: str, cycles: int = 1) -> None:
        """Fault injection on node's position frames for the next `cycles` cycles: 'drop' (the frame
        is lost on the bus; its counter value is used up), 'delay' (sent one cycle late, after the next
        frame), 'replay' (sent twice), 'counter_jump' (the alive counter skips ahead by 5 once)."""
        if kind not in ("drop", "delay", "replay", "counter_jump"):
            raise ValueError(f"unknown feedback fault {kind!r}")
        self._tamper[node] = [kind, cycles]

    def _send(self, d: Drive, base: int, stream: int, payload: bytes) -> None:
        cob = base + d.node.id
        t = self._tamper.get(d.node.id) if base == FEEDBACK_BASE else None
        if t is not None and t[0] == "counter_jump":
            d.tx_counter[stream] += 5
        frame = protect(payload, d.tx_counter[stream], cob)
        d.tx_counter[stream] += 1
        held, self._held = self._held, None
        if t is None or t[0] == "counter_jump":
            self._put(cob, frame)
        elif t[0] == "replay":
            self._put(cob, frame)
            self._put(cob, frame)
        elif t[0] == "delay":
            self._held = (cob, frame)
        if held is not None and held[0] == cob:
            self._put(*held)  # the delayed frame, after a newer one
        elif held is not None:
            self._held = held
        if t is not None:
            t[1] -= 1
            if t[1] <= 0:
                del self._tamper[d.node.id]

    def _put(self, cob: int, frame: bytes) -> None:
        """One cyclic frame on the bus: an FD frame with the bit rate switched on an FD bus."""
        if not self.bus.fd:
            self.network.send_message(cob, frame)
            return
        msg = can.Message(arbitration_id=cob, data=frame, is_extended_id=False, is_fd=True, bitrate_switch=True)
        with self.network.send_lock:
            self.network.bus.send(msg)

    # -- lifecycle -------------------------------------------------------------------------------
    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._watchdog is not None:
            self._watchdog.join(timeout=1.0)
        if self._clock is not None:
            self._clock.join(timeout=1.0)
        for d in self.drives:
            d.node.nmt.stop_heartbeat()
        self.network.disconnect()

    def __enter__(self) -> SimulatedArm:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
