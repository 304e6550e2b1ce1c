"""The simulator and the odometry as real processes, driven over Zenoh by the test.

The sim runs in lockstep and the test joins it as a participant (LockstepWheelDriver),
so a command of 4 s is applied for exactly 240 control ticks whatever the machine's load.
Odometry tolerance against ground truth: 2 mm and 0.005 rad over these short runs (the
sphere-contact wheels roll without measurable slip at 1 rad/s; see physics.py).
"""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import time

import msgspec
import pytest
import zenoh

from shared.contract.messages import Clock, GroundTruth, ServiceStats, SimInfo, StateBatch
from shared.core.kinematics import wrap_angle
from shared.core.timebase import Timebase
from shared.mesh.lockstep import LockstepParticipant
from shared.mesh.wheel_driver import LockstepWheelDriver

from conftest import REPO, LocalMesh, wait_for

pytestmark = pytest.mark.integration

ODOM_POSITION_TOL = 0.002  # m
ODOM_HEADING_TOL = 0.005  # rad


def driver_for(mesh: LocalMesh, **kwargs) -> LockstepWheelDriver:
    driver = LockstepWheelDriver(mesh.bus, mesh.keys, timeout=20.0, **kwargs)
    driver.start()
    return driver


def test_straight_at_one_rad_per_second_for_four_seconds_moves_about_020_m(mesh: LocalMesh):
    mesh.start_sim()
    mesh.start("odometry")
    driver = driver_for(mesh, with_odometry=True)
    segment = driver.drive(1.0, 1.0, 4.0)
    truth_dx = segment.end.truth.x - segment.start.truth.x
    assert segment.ticks == 240  # 4 s at the default 60 Hz control rate
    assert truth_dx == pytest.approx(0.20, abs=0.005)  # seed: x' = w r dt = 0.2 m
    assert abs(segment.end.truth.y - segment.start.truth.y) < 0.002
    odom_dx = segment.end.odom.x - segment.start.odom.x
    assert odom_dx == pytest.approx(truth_dx, abs=ODOM_POSITION_TOL)


def test_opposite_wheel_speeds_turn_by_two_w_r_dt_over_l(mesh: LocalMesh):
    mesh.start_sim()
    mesh.start("odometry")
    driver = driver_for(mesh, with_odometry=True)
    segment = driver.drive(-1.0, 1.0, 4.0)
    turned = wrap_angle(segment.end.truth.theta - segment.start.truth.theta)
    assert turned == pytest.approx(2 * 1.0 * 0.05 * 4.0 / 0.32, abs=0.02)  # 1.25 rad, seed Table 2
    drift = math.hypot(segment.end.truth.x - segment.start.truth.x, segment.end.truth.y - segment.start.truth.y)
    assert drift < 0.005  # it spins in place
    odom_turned = wrap_angle(segment.end.odom.theta - segment.start.odom.theta)
    assert odom_turned == pytest.approx(turned, abs=ODOM_HEADING_TOL)


def test_odometry_tracks_ground_truth_over_mixed_motion(mesh: LocalMesh):
    mesh.start_sim()
    mesh.start("odometry")
    driver = driver_for(mesh, with_odometry=True)
    start = driver.snapshot()
    for left, right, seconds in [(3.0, 3.0, 3.0), (-0.5, 0.5, 5.0), (2.0, 3.0, 4.0), (3.0, 3.0, 2.0)]:
        end = driver.drive(left, right, seconds).end
    # Express the truth in the frame where odometry started (both start at the same pose).
    c, s = math.cos(start.truth.theta), math.sin(start.truth.theta)
    dx, dy = end.truth.x - start.truth.x, end.truth.y - start.truth.y
    truth_local = (c * dx + s * dy, -s * dx + c * dy, wrap_angle(end.truth.theta - start.truth.theta))
    odom_local = (end.odom.x - start.odom.x, end.odom.y - start.odom.y, wrap_angle(end.odom.theta - start.odom.theta))
    assert math.hypot(truth_local[0], truth_local[1]) > 1.0  # it really went somewhere
    assert math.hypot(odom_local[0] - truth_local[0], odom_local[1] - truth_local[1]) < 4 * ODOM_POSITION_TOL
    assert abs(wrap_angle(odom_local[2] - truth_local[2])) < ODOM_HEADING_TOL


def test_command_timeout_stops_the_wheels(mesh: LocalMesh):
    mesh.start_sim("--command-timeout", "0.5")
    driver = driver_for(mesh)
    driver.command(3.0, 3.0)  # one command, then only promises without commands
    driver.next_tick()
    moving = driver.snapshot()
    assert min(moving.joints.velocity) > 0.5
    for _ in range(60):  # 1 s of sim time without a command
        driver.lockstep.promise(driver.clock.stamp_ns + 1)
        driver.next_tick()
    stopped = driver.snapshot()
    assert max(abs(v) for v in stopped.joints.velocity) < 0.05
    travelled = stopped.truth.x - moving.truth.x
    assert 0.05 < travelled < 0.15  # about 0.5 s at 0.15 m/s, then it stopped


def test_garbage_on_the_command_key_is_counted_and_the_sim_keeps_running(mesh: LocalMesh):
    mesh.start_sim()
    driver = driver_for(mesh)
    session = mesh.bus.session
    session.put(mesh.keys.cmd_wheels, b"\xc1 not msgpack", congestion_control=zenoh.CongestionControl.BLOCK)
    session.put(mesh.keys.cmd_wheels, msgspec.msgpack.encode({"left": "fast", "right": 1.0}),
                congestion_control=zenoh.CongestionControl.BLOCK)
    driver.hold(30)
    stats = mesh.bus.request(mesh.keys.stats("sim"), None, ServiceStats)
    assert stats.malformed.get(mesh.keys.cmd_wheels) == 2
    driver.command(1.0, 1.0)
    driver.next_tick()
    assert mesh.services["sim"].alive()
    assert stats.received.get(mesh.keys.cmd_wheels, 0) >= 1  # the driver's own commands


def test_a_plain_zenoh_client_reads_the_wire_format_without_this_project(mesh: LocalMesh):
    mesh.start("sim", "--realtime-factor", "5", hub=True)  # as by hand: real-time pacing, every tick published
    mesh.start("odometry")
    seen: dict[str, dict] = {}
    config = zenoh.Config()
    config.insert_json5("connect/endpoints", f'["{mesh.endpoint}"]')
    config.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(config) as session:
        subscriber = session.declare_subscriber(
            "wheelmesh/diffbot/**",
            lambda sample: seen.__setitem__(str(sample.key_expr), msgspec.msgpack.decode(sample.payload.to_bytes())),
        )
        wait_for(lambda: {"wheelmesh/diffbot/odom", "wheelmesh/diffbot/ground_truth", "wheelmesh/diffbot/joint_states",
                          "wheelmesh/diffbot/state", "wheelmesh/diffbot/odom/batch"} <= seen.keys(),
                 timeout=20, what="all streams")
        subscriber.undeclare()
    assert {"stamp_ns", "x", "y", "theta", "v", "omega"} <= seen["wheelmesh/diffbot/odom"].keys()
    assert {"stamp_ns", "x", "y", "theta", "v", "omega"} <= seen["wheelmesh/diffbot/ground_truth"].keys()
    joints = seen["wheelmesh/diffbot/joint_states"]
    assert joints["name"] == ["left_wheel_joint", "right_wheel_joint"]
    assert len(joints["position"]) == len(joints["velocity"]) == 2
    assert isinstance(joints["stamp_ns"], int)
    state, odom_batch = seen["wheelmesh/diffbot/state"], seen["wheelmesh/diffbot/odom/batch"]
    assert len(state["stamp_ns"]) == len(state["x"]) == len(state["left_position"]) >= 1
    assert {"stamp_ns", "x", "y", "theta", "v", "omega", "distance"} <= odom_batch.keys()


def test_sim_info_describes_the_world(mesh: LocalMesh):
    mesh.start_sim()
    info = mesh.bus.request_when_answering(mesh.keys.sim_info, None, SimInfo, timeout=20)
    assert info.physics_hz == 240 and info.control_hz == 60
    assert len(info.boxes) == 3
    for box in info.boxes:  # every box inside the seed's rectangle x in [-2.9, 0], y in [0, 3.75]
        assert box.center[0] - box.size[0] / 2 > -2.9 and box.center[0] + box.size[0] / 2 < 0
        assert box.center[1] - box.size[1] / 2 > 0 and box.center[1] + box.size[1] / 2 < 3.75
    assert info.nominal.radius == 0.05 and info.nominal.separation == 0.32


def test_sim_odometry_and_controller_stop_cleanly_on_sigterm(mesh: LocalMesh):
    sim = mesh.start_sim()
    odometry = mesh.start("odometry")
    controller = mesh.start("controller")
    wait_for(lambda: "lockstep participant joined: controller" in sim.output, timeout=20, what="controller to join")
    mesh.wait_until_answering("odometry")
    assert controller.stop(signal.SIGTERM) == 0 and odometry.stop(signal.SIGTERM) == 0
    wait_for(lambda: "participant left: controller" in sim.output, timeout=10, what="controller to leave")
    assert sim.stop(signal.SIGTERM) == 0
    assert all("session closed" in service.output for service in (sim, odometry, controller))


def test_a_participant_that_stops_answering_is_dropped_with_one_line_and_time_runs_on(mesh: LocalMesh):
    sim = mesh.start_sim("--lockstep-timeout", "2")
    LockstepParticipant(mesh.bus, mesh.keys, "sleepy")  # joins, never answers
    wait_for(lambda: "participant(s) sleepy did not answer tick 0" in sim.output, timeout=30, what="the drop")
    assert "dropped from the lockstep" in sim.output
    mesh.let_time_run()  # another participant promises: the sim steps, sleepy no longer holds it
    clocks = []
    mesh.bus.subscribe(mesh.keys.clock, Clock, clocks.append)
    wait_for(lambda: clocks and clocks[-1].tick > 100, timeout=30, what="time to run")
    assert sim.proc.poll() is None


def test_an_invalid_flag_is_one_line_not_a_traceback():
    result = subprocess.run([sys.executable, "-m", "services.cli", "sim", "--control-hz", "7"], cwd=REPO,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert result.stderr.strip() == "wheelmesh sim: error: --control-hz 7 must be positive and divide --physics-hz 240"


def test_services_started_before_the_simulator_join_its_lockstep(mesh: LocalMesh):
    mesh.start("odometry")
    mesh.start("controller")
    time.sleep(1.5)  # as under docker compose or a launcher: the hub comes up last
    sim = mesh.start_sim()
    clocks: list[int] = []
    mesh.bus.subscribe(mesh.keys.ground_truth, GroundTruth, lambda m: clocks.append(m.stamp_ns))
    wait_for(lambda: clocks and clocks[-1] > 2_000_000_000, timeout=30, what="2 s of sim time")
    assert "participant joined: controller" in sim.output  # odometry is no participant: it needs no future
    mesh.wait_until_answering("odometry")


def test_the_sim_never_steps_past_a_promise(mesh: LocalMesh):
    mesh.start_sim()
    mesh.bus.request_when_answering(mesh.keys.sim_info, None, SimInfo, timeout=30)
    ticks: list[int] = []
    mesh.bus.subscribe(mesh.keys.state, StateBatch, lambda batch: ticks.extend(batch.tick))
    participant = LockstepParticipant(mesh.bus, mesh.keys, "careful")
    timebase = Timebase()
    participant.promise(timebase.tick_stamp_ns(100) + 1)  # ticks 0..100 may be stepped, no more
    wait_for(lambda: ticks and ticks[-1] == 101, timeout=20, what="the sim to reach the promise")
    time.sleep(0.5)
    assert max(ticks) == 101  # waiting at tick 101: the first one not promised
    participant.promise(timebase.tick_stamp_ns(250) + 1)
    wait_for(lambda: ticks[-1] == 251, timeout=20, what="the next promise")
    time.sleep(0.5)
    assert max(ticks) == 251 and sorted(set(ticks)) == list(range(252))  # every tick once, in batches


def worst_second(samples: list[tuple[float, int]]) -> float:
    """The most sim time (s) in any one wall second of (wall s, stamp ns) samples."""
    worst, j = 0.0, 0
    for i, (wall, stamp) in enumerate(samples):
        j = max(j, i)
        while j + 1 < len(samples) and samples[j + 1][0] <= wall + 1.0:
            j += 1
        worst = max(worst, (samples[j][1] - stamp) * 1e-9)
    return worst


def test_the_realtime_factor_bounds_every_second_after_a_hold(mesh: LocalMesh):
    """A lockstep sim at x5 held 3 s (no participant yet) runs no second above x5 once
    time runs, where it used to race the held seconds back (15 sim s in the first)."""
    mesh.start_sim("--realtime-factor", "5")
    mesh.bus.request_when_answering(mesh.keys.sim_info, None, SimInfo, timeout=30)
    samples: list[tuple[float, int]] = []
    mesh.bus.subscribe(mesh.keys.clock, Clock, lambda clock: samples.append((time.monotonic(), clock.stamp_ns)))
    time.sleep(3.0)  # held: nobody to wait for
    mesh.let_time_run()
    wait_for(lambda: samples and samples[-1][0] - samples[0][0] > 4.0, timeout=30, what="4 s of paced time")
    moving = [sample for sample in samples if sample[1] > samples[0][1]]
    worst = worst_second(moving)
    assert worst <= 5 * 1.1, f"{worst:.2f} sim s in one wall second at x5"
    assert worst >= 5 * 0.8, worst  # and it does run at the factor


def test_bench_flags_that_cannot_give_a_figure_stop_it_before_any_run():
    """A spread of one calibration was a statistics.StatisticsError after ten minutes of
    runs; now it is one line before the first."""
    result = subprocess.run([sys.executable, "-m", "services.cli", "bench", "--calibration-seeds", "1"], cwd=REPO,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and result.stderr.count("\n") == 1, result.stderr
    assert "--calibration-seeds must be at least 2" in result.stderr
