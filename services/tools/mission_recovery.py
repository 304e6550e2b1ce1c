"""A boxes mission's recovery from a controller that went away mid-mission (its lockstep
token vanished: killed, crashed, restarted by `wheelmesh up`), which loses its goal queue.

The mission holds the sim, waits for a controller to come back and, if it is a new one,
sends what is left: the goals whose drive has no marker yet, the first of them re-aimed
from the current odometry pose at the target it had in the odometry frame (the chain of
goals from the start), so the course is the same.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from services.tools.mission_watch import MissionWatch
from shared.contract.keys import Keys
from shared.contract.messages import Goal, GoalsReply, GoalsRequest, Marker, MarkerList, Odometry
from shared.core.inverse_kinematics import MIN_DISTANCE, compose, goal_steps, relative_goal
from shared.mesh.bus import Bus
from shared.mesh.lockstep import LockstepHold

CONTROLLER_BACK_TIMEOUT_S = 60.0  # wall s the mission waits for a controller that went away


class ControllerRecovery:
    """Sends a mission's goals again to a controller that replaced the one it lost.
    `request(key, request, reply_type, timeout)` waits for its service to answer;
    `mark(stamp_ns, label)` asks the marker recorder for a marker."""

    def __init__(self, bus: Bus, keys: Keys, watch: MissionWatch, progress: Callable[[str], None],
                 request: Callable, mark: Callable[[int, str], Marker]):
        self.bus = bus
        self.keys = keys
        self.watch = watch
        self.progress = progress
        self.request = request
        self.mark = mark

    def resend(self, goals: list[Goal], start: tuple[float, float, float], markers_before: int,
               instance: int) -> tuple[int, GoalsReply] | None:
        """Wait for a controller; if it is a new one (restarted: its queue is gone), send it
        the goals it had not done (no drive marker, not counted done in its status; a drive
        counted done whose marker request died with it is marked now), the first re-aimed
        from the current pose: (goals sent, its reply); None if the same controller came
        back (a link that went down and up) with its queue."""
        watch = self.watch
        self.progress("mission: the controller went away; holding time still until it is back")
        watch.controller_lost = False
        # Held from now on: the robot without its controller stops within the sim's command
        # timeout, and in a fleet the others would drive on into it.
        with LockstepHold(self.bus, self.keys, "mission") as now_ns:
            watch.wait(lambda: watch.controller_present, "the controller to come back", CONTROLLER_BACK_TIMEOUT_S)
            # Goals without goals: which controller it is (its status waits for ticks, held).
            now = self.request(self.keys.controller_goals, GoalsRequest(goals=[]), GoalsReply,
                               CONTROLLER_BACK_TIMEOUT_S)
            if now.instance == instance:
                self.progress("mission: the same controller is back, with its goals")
                return None
            # The new controller has nothing to do: the robot stands while we look.
            recorded = {m.label: m for m in self.request(self.keys.markers, None, MarkerList,
                                                         CONTROLLER_BACK_TIMEOUT_S).markers[markers_before:]}
            for label, stamp in watch.finished.items():
                if label not in recorded:
                    # Its drive ended, but the mark request died with the controller.
                    recorded[label] = self.mark(stamp, label)
            left = [index for index, goal in enumerate(goals) if goal.label not in recorded]
            odom = self._odometry_at(now_ns)
            pose = (odom.x, odom.y, odom.theta)
            resent = []
            if left:
                first = left[0]
                target = target_in_odometry_frame(goals, first, start, recorded, watch.status.mode)
                again = relative_goal(pose, target, goals[first].label)
                if goal_steps(again)[1] < MIN_DISTANCE:
                    # Its drive ended before the controller could report it: mark it now.
                    self.mark(odom.stamp_ns, goals[first].label)
                resent = [Goal(x=again.x, y=again.y, theta=again.theta, label=again.label),
                          *(goals[index] for index in left[1:])]
            if resent:
                reply = self.request(self.keys.controller_goals, GoalsRequest(goals=resent, start_stamp_ns=now_ns),
                                     GoalsReply, CONTROLLER_BACK_TIMEOUT_S)
                watch.hand([goal.label for goal in resent], reply)
            else:  # every drive is done: wait for the new controller to be idle
                reply = now
        self.progress(f"mission: a new controller is there; {len(resent)} goal(s) sent again from "
                      f"({pose[0]:.3f}, {pose[1]:.3f}, {pose[2]:.3f})")
        return len(resent), reply

    def _odometry_at(self, stamp_ns: int) -> Odometry:
        """The odometry of the held tick (it may still be on its way)."""
        deadline = time.monotonic() + CONTROLLER_BACK_TIMEOUT_S
        while True:
            odom = self.request(self.keys.odom_pose, None, Odometry, CONTROLLER_BACK_TIMEOUT_S)
            if odom.stamp_ns >= stamp_ns or time.monotonic() > deadline:
                return odom
            time.sleep(0.05)


def target_in_odometry_frame(goals: list[Goal], index: int, start: tuple[float, float, float],
                             recorded: dict[str, Marker], mode: str) -> tuple[float, float, float]:
    """Where goal `index` ends in the odometry frame, as the controller would have aimed it:
    in closed loop chained on the targets before it from `start`; in open loop (each goal
    timed from where the last one really ended) from the odometry pose of the marker of
    the drive before it."""
    if mode == "open-loop" and index > 0 and goals[index - 1].label in recorded:
        previous = recorded[goals[index - 1].label].odom
        return compose((previous.x, previous.y, previous.theta), goals[index])
    pose = start
    for goal in goals[:index + 1]:
        pose = compose(pose, goal)
    return pose
