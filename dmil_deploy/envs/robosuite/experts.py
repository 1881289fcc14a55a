"""The scripted experts of the Panda tasks, one class per task (`EXPERTS`), each a `PandaExpert` (control.py: the
phases, the P control of the grip site, the top-down pick) reading its task through a `Scene` (scene.py).

Recipes:

    Lift               top-down over the cube (closing yaw along a cube face), descend, close, lift 20 cm
    Stack              pick A as in Lift (fingers opened across A->B when B is close), lift, carry with the A->B
                       offset, lower A to 4 mm above B, open, back off
    PickPlace*         (Can, Milk, Bread, Cereal) pick the object top-down, lift to z = 1.0, carry to 6 cm inside its
                       bin quadrant's corner nearest the robot (a centre can be out of reach at that height), open,
                       back off
    Door               hand horizontal pointing into the door, fingers closing across the lever; press the lever past
                       1.15 rad rolling the hand with it, then pull along the panel's outward normal (every step)
    NutAssembly*       (Square, Round) pick the handle top-down (fingers along the nut's y), lift, turn the nut so the
                       handle does not point away from the robot (wrist-limit aware), carry the nut's centre over its
                       peg, lower, open
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from dmil_deploy.envs.geometry import frame, quat_xyzw_to_mat, rot_y, top_down, yaw_of
from dmil_deploy.envs.robosuite.control import CLOSE, OPEN, PandaExpert

NUT_MIN_YAW = np.radians(105.0)
Q7_SAFE = 2.5  # rad; the Panda's wrist joint stops at +-2.9
Q7_STOP = 2.75  # rad; the nut's carrying turn stops here
Q7_PER_YAW = 1.2  # measured: q7 moves ~1.15 rad the other way per rad of top-down hand yaw
STALL = 120  # steps after which a carry that the wrist's limits stop short of its target ends where it is


class LiftExpert(PandaExpert):
    def policy(self) -> np.ndarray:
        pos, quat = self.scene.pose(self.scene.a_id)
        if self.r is None:
            self.r = top_down(self.grasp_yaw(quat_xyzw_to_mat(quat), 0, np.pi / 2))
        r = self.r
        a = self.pick(pos, r, pos[2])
        if a is not None:
            return a
        target = self.eef().copy()
        target[:2] = self.hold[:2]
        target[2] = self.hold[2] + 0.2
        return self.act(target, r, CLOSE)


class StackExpert(PandaExpert):
    def policy(self) -> np.ndarray:
        env = self.env
        a_pos, a_quat = self.scene.pose(self.scene.a_id)
        b_pos, _ = self.scene.pose(self.scene.b_id)
        if self.r is None:
            yaw = self.grasp_yaw(quat_xyzw_to_mat(a_quat), 0, np.pi / 2)
            to_b = b_pos[:2] - a_pos[:2]
            if np.linalg.norm(to_b) < 0.12:  # B is close: open the fingers across A->B, not onto B
                heading = float(np.arctan2(to_b[1], to_b[0]))
                yaw = max((yaw, yaw + np.pi / 2), key=lambda y: abs(np.sin(y - heading)))
                yaw = self.nearer_twin(yaw)
            self.r = top_down(yaw)
        r = self.r
        a = self.pick(a_pos, r, a_pos[2])
        if a is not None:
            return a
        eef = self.eef()
        stacked_z = b_pos[2] + env.cubeB.size[2] + env.cubeA.size[2]
        if self.phase == 3:  # lift and carry A over B
            goal_a = np.array([b_pos[0], b_pos[1], stacked_z + 0.05])
            if np.linalg.norm((goal_a - a_pos)[:2]) < 0.006 and abs(goal_a[2] - a_pos[2]) < 0.02:
                self.goto(4)
            elif a_pos[2] < stacked_z + 0.03:  # lift first
                return self.act(eef + np.array([0, 0, goal_a[2] - a_pos[2]]), r, CLOSE)
            else:
                return self.act(eef + goal_a - a_pos, r, CLOSE)
        if self.phase == 4:  # lower A onto B
            goal_a = np.array([b_pos[0], b_pos[1], stacked_z + 0.004])
            if abs(goal_a[2] - a_pos[2]) < 0.004 or self.phase_t > 40:
                self.goto(5)
                self.hold = eef.copy()
            else:
                return self.act(eef + goal_a - a_pos, r, CLOSE)
        if self.phase == 5:  # release
            if self.fingers_settled():
                self.goto(6)
            else:
                return self.act(self.hold, r, OPEN)
        return self.act(self.hold + np.array([0, 0, 0.1]), r, OPEN)


class PickPlaceExpert(PandaExpert):
    """Pick the task's object top-down, lift to z = 1.0, carry it over its bin quadrant, open, back off.

    Per object (`GRASP`): the grasp yaw, the grasp height, the carrying speed and height. A cylinder keeps the hand's
    current closing yaw; a box closes across its faces along `axis` (mod `period`), and of a square box's two ways
    the one whose open hand lies along the nearest bin wall, not into it. The tall boxes are grasped 2.8 cm below
    their top (the palm touches it higher up), carried at half speed (or they slip out of the fingers) and 8 cm
    higher (or they catch on the bins' walls). Each quadrant's centre can be out of reach at carrying height, so
    the hand aims at the reachable corner: 6 cm inside the quadrant's edges, on the side nearest the robot's base;
    where the wrist's limits stop the hand short of it, the carry ends over the quadrant after STALL steps.
    """

    # object: (closing axis in its frame or None for a cylinder, its period, grasp z above its centre, carrying
    # speed, carrying height of the grip site)
    GRASP: ClassVar[dict[str, tuple[int | None, float, float, float, float]]] = {
        "Can": (None, np.pi, 0.01, 1.0, 1.0),
        "Milk": (0, np.pi / 2, 0.048, 0.5, 1.08),
        "Bread": (0, np.pi / 2, 0.0, 0.5, 1.0),
        "Cereal": (1, np.pi, 0.047, 0.5, 1.08),
    }
    INSET = 0.06

    def quadrant(self) -> tuple[np.ndarray, np.ndarray]:
        """The object's target quadrant of bin 2: its centre (x, y) and half its size."""
        return self.env.target_bin_placements[self.env.object_id][:2], self.env.bin_size[:2] / 4

    def drop_point(self, height: float = 1.0) -> np.ndarray:
        centre, half = self.quadrant()
        inner = half - self.INSET
        base = np.array(self.sim.data.body_xpos[self.scene.base_id])[:2]
        return np.array([*np.clip(base, centre - inner, centre + inner), height])

    def over_quadrant(self, pos: np.ndarray) -> bool:
        """The object is over its quadrant, 2 cm inside its edges (where the wrist stops short of the drop point)."""
        centre, half = self.quadrant()
        return bool(np.all(np.abs(pos[:2] - centre) < half - 0.02))

    def grasp_rotation(self, pos: np.ndarray, quat: np.ndarray, axis: int | None, period: float) -> np.ndarray:
        if axis is None:
            return top_down(yaw_of(self.eef_rot()))
        yaw = self.grasp_yaw(quat_xyzw_to_mat(quat), axis, period)
        if period < np.pi:  # two ways to close: the open hand along the nearest wall of the start bin
            off = pos[:2] - self.env.bin1_pos[:2]
            gap = self.env.bin_size[:2] / 2 - np.abs(off)  # distance to the x walls, to the y walls
            along = 0.0 if gap[1] < gap[0] else np.pi / 2  # yaw whose closing direction runs along that wall
            yaw = min((yaw, yaw + np.pi / 2), key=lambda y: abs(np.sin(y - along)))
            yaw = self.nearer_twin(yaw)
        return top_down(yaw)

    def policy(self) -> np.ndarray:
        pos, quat = self.scene.pose(self.scene.a_id)
        axis, period, dz, speed, height = self.GRASP[self.env.objects[self.env.object_id].name]
        if self.r is None:
            self.r = self.grasp_rotation(pos, quat, axis, period)
        r = self.r
        a = self.pick(pos, r, pos[2] + dz, above=0.1)
        if a is not None:
            return a
        eef = self.eef()
        drop = self.drop_point(height)
        if self.phase == 3:  # lift straight up, then carry
            if eef[2] < height - 0.05 and np.linalg.norm((drop - eef)[:2]) > 0.05:
                return self.act(np.array([eef[0], eef[1], drop[2]]), r, CLOSE, pos_max=speed)
            if np.linalg.norm(drop - eef) < 0.015 or (self.phase_t > STALL and self.over_quadrant(pos)):
                self.goto(4)
                self.hold = eef.copy()
            else:
                return self.act(drop, r, CLOSE, pos_max=speed)
        if self.phase == 4:  # release
            if self.fingers_settled():
                self.goto(5)
            else:
                return self.act(self.hold, r, OPEN)
        return self.act(self.hold + np.array([0, 0, 0.1]), r, OPEN)


class DoorExpert(PandaExpert):
    # The lever (latch body frame L) sticks out along +x_L on the -y_L (robot) side of the panel and turns about
    # y_L; a positive angle presses its tip down. The hand is horizontal, pointing into the door (site z = +y_L),
    # fingers closing across the lever's height (site x = -+z_L).
    GRASP = np.array([0.10, -0.10, 0.0])  # the grip point in the lever's frame

    def reset(self) -> None:
        super().reset()
        self.g: np.ndarray | None = None  # the grasp rotation in L, the closing sign nearest the current hand

    def policy(self) -> np.ndarray:
        env, sim = self.env, self.sim
        l_pos = np.array(sim.data.body_xpos[self.scene.a_id])
        l_rot = np.array(sim.data.body_xmat[self.scene.a_id]).reshape(3, 3)
        d_rot = np.array(sim.data.body_xmat[self.scene.b_id]).reshape(3, 3)
        lever = float(sim.data.qpos[env.handle_qpos_addr])
        if self.g is None:
            cands = [frame(np.array([0.0, 0.0, s]), np.array([0.0, 1.0, 0.0])) for s in (-1.0, 1.0)]
            self.g = min(cands, key=lambda g: self.rot_err(l_rot @ g))
        g = self.g

        def pose(angle: float, offset: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            r = l_rot @ rot_y(angle - lever)  # the lever frame turned to `angle`
            return l_pos + r @ (self.GRASP + offset), r @ g

        eef = self.eef()
        if self.phase == 0:  # in front of the lever
            target, r = pose(lever, np.array([0.0, -0.08, 0.0]))
            if (np.linalg.norm(target - eef) < 0.01 and self.rot_err(r) < 0.08) or self.phase_t > 80:
                self.goto(1)
            else:
                return self.act(target, r, OPEN)
        if self.phase == 1:  # slide the fingers around it
            target, r = pose(lever, np.zeros(3))
            if np.linalg.norm(target - eef) < 0.008 or self.phase_t > 40:
                self.goto(2)
            else:
                return self.act(target, r, OPEN)
        if self.phase == 2:  # close
            target, r = pose(lever, np.zeros(3))
            if self.fingers_settled():
                self.goto(3)
            else:
                return self.act(target, r, CLOSE)
        press = min(lever + 0.3, 1.35)
        if self.phase == 3:  # press the lever down, rolling the hand with it
            target, r = pose(press, np.zeros(3))
            if lever > 1.15:
                self.goto(4)
            else:
                return self.act(target, r, CLOSE)
        # pull along the panel's outward normal (-y of the door body), keeping the lever pressed
        target, r = pose(min(lever + 0.1, 1.35), np.zeros(3))
        return self.act(target - d_rot[:, 1] * 0.1, r, CLOSE)


class NutAssemblyExpert(PandaExpert):
    # Grasp the handle top-down 8 mm outward of its centre along the nut's x, so the fingers clear the ring, the
    # fingers closing along the nut's y; carry the nut's centre over its peg (turning the handle away from pointing
    # out of reach), lower it around the peg, release, back off.
    # where the fingers grip the handle along the nut's x (the handle's centre: 0.054 / 0.060 m)
    HANDLE: ClassVar[dict[str, float]] = {"SquareNut": 0.062, "RoundNut": 0.068}

    def reset(self) -> None:
        super().reset()
        self.turn: np.ndarray | None = None  # the hand's rotation while carrying (the planned turn)
        self.frozen = False  # the wrist reached its stop: the turn was frozen where it was
        self.lifted = False  # the nut cleared the peg once

    def q7(self) -> float:
        return float(self.sim.data.qpos[self.scene.q7_addr])

    def plan_turn(self, n_rot: np.ndarray) -> float:
        """The hand's yaw turn while carrying the nut, once grasped.

        Placing with the handle pointing away (+x) puts the hand out of reach, so the nut is turned until the handle
        points at least `NUT_MIN_YAW` off +x, either way round. A +yaw turn of the hand moves the wrist joint q7 by
        about -Q7_PER_YAW times as much: take the nearer way unless that would drive q7 past +-Q7_SAFE; no turn
        at all if neither way fits (a turn near pi or more would be taken the short way round by the controller).
        """
        psi = yaw_of(n_rot)
        if abs(psi) >= NUT_MIN_YAW:
            return 0.0
        near = float(np.copysign(NUT_MIN_YAW, psi)) - psi
        far = near - float(np.copysign(2 * NUT_MIN_YAW, near))
        q7 = self.q7()
        for turn in (near, far):
            if abs(q7 - Q7_PER_YAW * turn) < Q7_SAFE and abs(turn) < np.pi - 0.2:
                return turn
        return 0.0

    def policy(self) -> np.ndarray:
        n_pos, n_quat = self.scene.pose(self.scene.a_id)
        n_rot = quat_xyzw_to_mat(n_quat)
        peg = np.array(self.sim.data.body_xpos[self.scene.b_id])
        grip = self.HANDLE[self.env.nuts[self.env.nut_id].name]
        handle = n_pos + n_rot @ np.array([grip, 0.0, 0.0])
        if self.r is None:
            self.r = top_down(self.grasp_yaw(n_rot, 1, np.pi))
        a = self.pick(handle, self.r, handle[2] + 0.004)
        if a is not None:
            return a
        eef = self.eef()
        if self.turn is None:
            self.turn = top_down(yaw_of(self.eef_rot()) + self.plan_turn(n_rot))
        if abs(self.q7()) > Q7_STOP and not self.frozen:  # the wrist is nearly at its stop: turn no further
            self.frozen, self.turn = True, top_down(yaw_of(self.eef_rot()))
        r = self.turn
        table_z = self.env.table_offset[2]
        if self.phase == 3:  # lift clear of the peg, carry the nut's centre over it
            goal = np.array([peg[0], peg[1], table_z + 0.16])
            if n_pos[2] > table_z + 0.15:
                self.lifted = True  # once clear, carry on even if the nut sags a little
            if not self.lifted:  # straight up (turning slowly)
                up = np.array([self.hold[0], self.hold[1], eef[2] + table_z + 0.18 - n_pos[2]])
                return self.act(up, r, CLOSE, rot_max=0.3)
            if np.linalg.norm((goal - n_pos)[:2]) > 0.005 or self.rot_err(r) > 0.1:
                return self.act(eef + goal - n_pos, r, CLOSE, rot_max=0.3)
            self.goto(4)
        if self.phase == 4:  # lower around the peg
            goal = np.array([peg[0], peg[1], table_z + 0.03])
            if n_pos[2] < table_z + 0.035 or self.phase_t > 50:
                self.goto(5)
                self.hold = eef.copy()
            else:
                return self.act(eef + goal - n_pos, r, CLOSE)
        if self.phase == 5:  # release
            if self.fingers_settled():
                self.goto(6)
            else:
                return self.act(self.hold, r, OPEN)
        return self.act(self.hold + np.array([0, 0, 0.15]), r, OPEN)


EXPERTS: dict[str, type[PandaExpert]] = {
    "Lift": LiftExpert,
    "Stack": StackExpert,
    "PickPlaceCan": PickPlaceExpert,
    "PickPlaceMilk": PickPlaceExpert,
    "PickPlaceBread": PickPlaceExpert,
    "PickPlaceCereal": PickPlaceExpert,
    "Door": DoorExpert,
    "NutAssemblySquare": NutAssemblyExpert,
    "NutAssemblyRound": NutAssemblyExpert,
}
