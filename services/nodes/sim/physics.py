"""PyBullet physics of the world and its robots; no messaging here.

Repeatable wheel contact: each wheel *collides* as a sphere of the wheel's radius
(it looks like a cylinder). A sphere touches the ground in exactly one point, in the
wheel's mid-plane, so the effective track width is the joint separation and the rolling
radius is the sphere radius, whatever the speed. A cylinder's contact manifold wanders
across its face and the effective track width then drifts between runs. The caster is
a frictionless sphere, so it carries load but no traction.

An isotropic floor: the contacts are solved exactly (PyBullet's MLCP solver with Dantzig's
method), not by its default iterative solver, which stops once its residual is below a
threshold. Stopped early, the friction it leaves unsolved depends on how the robot's motion
splits between the floor's two friction directions, which are world X and Y: a straight
3.75 m leg slipped -30 urad in yaw along X and +432 urad at 45 degrees, and the open loop's
heading walk compounded it lap after lap. Solved exactly, the same legs slip under 0.1 urad,
and a tick of physics costs less than half as much (docs/results.md, "An isotropic floor";
tests/test_floor.py).
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import math
import os
import sys
import tempfile
from pathlib import Path


@contextlib.contextmanager
def _silenced(stream):
    """What PyBullet's C code prints on `stream` (stdout or stderr) goes to /dev/null: its
    build time at import, its solver's name when the solver is switched."""
    try:
        fd = stream.fileno()
    except (AttributeError, OSError, ValueError):  # no real stream (e.g. captured)
        yield
        return
    stream.flush()
    saved = os.dup(fd)
    try:
        with open(os.devnull, "wb") as devnull:
            os.dup2(devnull.fileno(), fd)
            try:
                yield
            finally:
                ctypes.CDLL(None).fflush(None)  # the C library buffers it: flush into /dev/null
    finally:
        os.dup2(saved, fd)
        os.close(saved)


def _import_pybullet_quietly():
    with _silenced(sys.stderr):
        import pybullet
    return pybullet


pybullet = _import_pybullet_quietly()
import pybullet_data  # noqa: E402  (after pybullet, which it belongs to)

from services.nodes.sim.robot import TrueRobot  # noqa: E402
from shared.contract.course import BUMP_RADIUS, DEFAULT_WORLD, WORLDS  # noqa: E402
from shared.contract.messages import Box, FloorPatch  # noqa: E402
from shared.contract.robot_model import robot_urdf  # noqa: E402

SOLVER_ITERATIONS = 100  # the iterative solver's, for the constraints the exact one leaves to it
# Constraint force mixing: the exact solver's systems are singular without a little (its
# slips then came out as the iterative solver's); 1e-5 to 1e-8 gave the same poses.
SOLVER_CFM = 1e-7


class Physics:
    """One PyBullet client with the ground, the world's boxes and one or more robots."""

    def __init__(self, robots: TrueRobot | list[TrueRobot], *, physics_hz: float, gui: bool = False,
                 world: str = DEFAULT_WORLD, names: list[str] | None = None,
                 starts: list[tuple[float, float, float]] | None = None, floor: list[FloorPatch] | None = None):
        """`names` and `starts` (x, y, theta) per robot, default one robot at the origin;
        `floor`: patches of other friction and bumps (shared/contract/course.py)."""
        robots = [robots] if isinstance(robots, TrueRobot) else list(robots)
        names = names or [f"robot {index}" for index in range(len(robots))]
        starts = starts or [(0.0, 0.0, 0.0)] * len(robots)
        if not len(robots) == len(names) == len(starts):
            raise ValueError("one name and one start pose per robot")
        for robot in robots:
            robot.validate()
        self.dt = 1.0 / physics_hz
        self.client = pybullet.connect(pybullet.GUI if gui else pybullet.DIRECT)
        self._p = _Bound(self.client)
        self._p.setAdditionalSearchPath(pybullet_data.getDataPath())
        with _silenced(sys.stdout):  # "PyBullet: Constraint Solver: MLCP + Dantzig", "switched solver"
            self._p.setPhysicsEngineParameter(
                fixedTimeStep=self.dt,
                numSolverIterations=SOLVER_ITERATIONS,
                deterministicOverlappingPairs=1,
                constraintSolverType=pybullet.CONSTRAINT_SOLVER_LCP_DANTZIG,
                globalCFM=SOLVER_CFM,
            )
        self._p.setGravity(0, 0, -9.81)
        self.plane = self._p.loadURDF("plane.urdf")
        self.boxes = WORLDS[world]
        self.floor = list(floor or [])
        # The ground a wheel rolls on (no contact worth reporting), and what else can touch
        # a robot, by body id: the boxes and the other robots.
        self.ground = {self.plane, *(self._add_floor(patch) for patch in self.floor)}
        self.names: dict[int, str] = {self._add_box(box): box.name for box in self.boxes}
        self.robots = [RobotBody(self._p, robot, start, self.ground, self.names) for robot, start in
                       zip(robots, starts, strict=True)]
        for body, name in zip(self.robots, names, strict=True):
            self.names[body.body] = name
        self.settle()

    def _add_box(self, box: Box) -> int:
        half = [s / 2.0 for s in box.size]
        shape = self._p.createCollisionShape(pybullet.GEOM_BOX, halfExtents=half)
        visual = self._p.createVisualShape(pybullet.GEOM_BOX, halfExtents=half, rgbaColor=(0.8, 0.55, 0.25, 1))
        return self._p.createMultiBody(0, shape, visual, basePosition=box.center)

    def _add_floor(self, patch: FloorPatch) -> int:
        """A patch: a slab 1 mm high of its own friction; a bump: a cylinder across the
        path, sunk so that it stands its height above the ground."""
        if patch.name == "bump":
            height = patch.size[2]
            rotation = self._p.getQuaternionFromEuler((math.pi / 2, 0, 0))  # the cylinder's axis along y
            shape = self._p.createCollisionShape(pybullet.GEOM_CYLINDER, radius=BUMP_RADIUS, height=patch.size[1])
            visual = self._p.createVisualShape(pybullet.GEOM_CYLINDER, radius=BUMP_RADIUS, length=patch.size[1],
                                               rgbaColor=(0.3, 0.3, 0.3, 1))
            body = self._p.createMultiBody(0, shape, visual, basePosition=(patch.center[0], patch.center[1],
                                                                           height - BUMP_RADIUS),
                                           baseOrientation=rotation)
        else:
            half = [s / 2.0 for s in patch.size]
            shape = self._p.createCollisionShape(pybullet.GEOM_BOX, halfExtents=half)
            visual = self._p.createVisualShape(pybullet.GEOM_BOX, halfExtents=half, rgbaColor=(0.5, 0.6, 0.8, 1))
            body = self._p.createMultiBody(0, shape, visual, basePosition=patch.center)
        self._p.changeDynamics(body, -1, lateralFriction=patch.friction)
        return body

    def settle(self, steps: int = 120) -> None:
        """Let the robots come to rest on their wheels and casters before time starts."""
        for _ in range(steps):
            self._p.stepSimulation()

    def step(self, steps: int) -> None:
        for _ in range(steps):
            self._p.stepSimulation()

    def place(self, index: int, x: float, y: float, theta: float) -> None:
        """Teleport robot `index`, at rest, and let the world settle."""
        self.robots[index].place(x, y, theta)
        self.settle()

    def close(self) -> None:
        if pybullet.isConnected(self.client):
            pybullet.disconnect(self.client)


class RobotBody:
    """One robot in a Physics world: its motors, encoders, pose and contacts."""

    def __init__(self, p: _Bound, robot: TrueRobot, start: tuple[float, float, float], ground: set[int],
                 names: dict[int, str]):
        self._p = p
        self.robot = robot
        self._names = names  # the world's, by body id (shared: it grows as robots are added)
        self._mean_radius = (robot.radius_left + robot.radius_right) / 2.0
        with tempfile.TemporaryDirectory() as tmp:
            urdf = Path(tmp) / "diffbot.urdf"
            urdf.write_text(robot_urdf(robot.radius_left, robot.radius_right, robot.separation,
                                       chassis_mass=robot.chassis_mass, wheel_mass=robot.wheel_mass))
            x, y, theta = start
            self.body = p.loadURDF(str(urdf), basePosition=(x, y, self._mean_radius),
                                   baseOrientation=p.getQuaternionFromEuler((0, 0, theta)))
        self._not_contacts = frozenset(ground) | {self.body}  # the ground it rolls on, and itself
        joint_index = {p.getJointInfo(self.body, i)[1].decode(): i for i in range(p.getNumJoints(self.body))}
        self.wheels = [joint_index[name] for name in robot.joints]
        # PyBullet reports the base's centre of mass; base_link is offset from it.
        inertial_pos, inertial_orn = p.getDynamicsInfo(self.body, -1)[3:5]
        self._com_to_link = p.invertTransform(inertial_pos, inertial_orn)
        caster = joint_index["caster_joint"]
        for wheel in self.wheels:
            p.changeDynamics(
                self.body, wheel, lateralFriction=robot.wheel_friction,
                spinningFriction=0.0, rollingFriction=0.0, linearDamping=0.0, angularDamping=0.0,
            )
        p.changeDynamics(self.body, caster, lateralFriction=0.0, spinningFriction=0.0, rollingFriction=0.0)
        p.changeDynamics(self.body, -1, linearDamping=0.0, angularDamping=0.0)
        self.set_wheel_rates(0.0, 0.0)

    def set_wheel_rates(self, left: float, right: float) -> None:
        """Velocity-controlled wheel motors, torque-limited (rad/s)."""
        self._p.setJointMotorControlArray(
            self.body, self.wheels, pybullet.VELOCITY_CONTROL,
            targetVelocities=[left, right],
            forces=[self.robot.wheel_torque_limit] * 2,
        )

    def wheel_states(self) -> tuple[list[float], list[float]]:
        """(positions rad, velocities rad/s) of (left, right)."""
        left, right = self._p.getJointStates(self.body, self.wheels)
        return [left[0], right[0]], [left[1], right[1]]

    def pose(self) -> tuple[float, float, float, float, float]:
        """(x, y, yaw, forward speed, yaw rate) of base_link in the world."""
        com_pos, com_orn = self._p.getBasePositionAndOrientation(self.body)
        (x, y, _z), quat = self._p.multiplyTransforms(com_pos, com_orn, *self._com_to_link)
        yaw = self._p.getEulerFromQuaternion(quat)[2]
        (vx, vy, _vz), (_wx, _wy, wz) = self._p.getBaseVelocity(self.body)
        return x, y, yaw, vx * math.cos(yaw) + vy * math.sin(yaw), wz

    def contacts(self) -> list[str]:
        """The names of what touches the robot now (boxes, other robots), the ground aside (sorted)."""
        touching = {point[2] for point in self._p.getContactPoints(bodyA=self.body)}
        if touching <= self._not_contacts:  # every tick but those of a collision
            return []
        return sorted(self._names.get(body, f"body {body}") for body in touching - self._not_contacts)

    def place(self, x: float, y: float, theta: float) -> None:
        """Teleport the robot, at rest; wheel encoder angles keep their values (the world
        settles after: `Physics.place`)."""
        quat = self._p.getQuaternionFromEuler((0, 0, theta))
        link_to_com = self._p.invertTransform(*self._com_to_link)
        com_pos, com_orn = self._p.multiplyTransforms((x, y, self._mean_radius), quat, *link_to_com)
        self._p.resetBasePositionAndOrientation(self.body, com_pos, com_orn)
        self._p.resetBaseVelocity(self.body, (0, 0, 0), (0, 0, 0))
        positions, _ = self.wheel_states()
        for wheel, angle in zip(self.wheels, positions, strict=True):
            self._p.resetJointState(self.body, wheel, angle, 0.0)
        self.set_wheel_rates(0.0, 0.0)


class _Bound:
    """pybullet's module functions bound to one physics client id."""

    def __init__(self, client: int):
        self._client = client

    def __getattr__(self, name: str):
        # Bound once, in C (no Python frame per call): the stepping thread makes a dozen
        # of these calls every tick.
        call = functools.partial(getattr(pybullet, name), physicsClientId=self._client)
        setattr(self, name, call)
        return call
