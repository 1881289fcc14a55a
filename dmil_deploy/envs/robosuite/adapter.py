"""robosuite 1.5 (Panda arm, OSC_POSE): a family of manipulation tasks with scripted experts, one shared layout.

Every task is built with the BASIC composite controller (OSC_POSE arm + gripper), 20 Hz control, object
observations on, no cameras. Every reset draws the initial placement (and robot joint noise) from the episode's
seed: the env's `rng` is re-seeded in place, which is the generator robosuite's placement samplers and robot
reset share, so the same seed gives the same placement and different seeds different ones.

Actions (7-d, in [-1, 1]): [dx dy dz drx dry drz grip]. Position deltas are scaled by robosuite to 5 cm and
rotation deltas (axis-angle, world/base frame) to 0.5 rad per unit; grip +1 closes the fingers, -1 opens them.

Observation (66-d float32, the same layout for every task so one network serves the family):

    [0:50]   robot0_proprio-state, in robosuite's order:
               [0:7] joint_pos  [7:14] joint_pos_cos  [14:21] joint_pos_sin  [21:28] joint_vel  [28:35] joint_acc
               [35:38] eef_pos  [38:42] eef_quat  [42:46] eef_quat_site  [46:48] gripper_qpos  [48:50] gripper_qvel
    [50:53]  object A position (world frame, m)
    [53:57]  object A quaternion (x, y, z, w; robosuite's convention)
    [57:60]  object B position
    [60:64]  object B quaternion (x, y, z, w)
    [64:66]  articulation scalars: [door hinge angle, door lever (latch) angle] in rad

Objects A / B per task (absolute poses read from the simulator: the `*_to_robot0_eef_*` observables are zeros
in the first observation after a reset in PickPlace and NutAssembly, so they are not used):

    Lift               A = the cube                  B = zeros                               articulation = zeros
    Stack              A = cubeA (picked up)         B = cubeB (the base)                    articulation = zeros
    PickPlaceCan       A = the can                   B = the can's target quadrant of bin 2  articulation = zeros
                                                         (fixed; centre at bin height, quat identity)
    Door               A = the lever (latch body)    B = the door panel (door body)          articulation = hinge, lever
    NutAssemblySquare  A = the square nut            B = the square peg (fixed)              articulation = zeros

Success is robosuite's own `_check_success()`. The scripted experts read the simulator directly and keep a
phase state machine (reset on `reset`). They P-control the grip site position, `clip(10 * (target - eef))` (plus a
small I term near fine targets: joint friction otherwise leaves a few-mm offset once the commanded delta gets
small), and its orientation by the axis-angle error `log(R_target R_site^T)`; the fingers close along the x-axis
of the grip site (`robot0_eef_quat_site`) and its z-axis is the approach direction. Recipes:

    Lift               top-down over the cube (closing yaw along a cube face), descend, close 12 steps, lift 20 cm
    Stack              pick A as in Lift (fingers opened across A->B when B is close), lift, carry with the A->B
                       offset, lower A to 4 mm above B, open, back off
    PickPlaceCan       pick the can top-down, lift to z = 1.0, carry to 6 cm inside the quadrant's robot-side corner
                       (its centre is out of reach at that height), open, back off
    Door               hand horizontal pointing into the door, fingers closing across the lever; press the lever past
                       1.15 rad rolling the hand with it, then pull along the panel's outward normal (every step)
    NutAssemblySquare  pick the handle top-down (fingers along the nut's y), lift, turn the nut so the handle does not
                       point away from the robot (wrist-limit aware), carry the nut's centre over the peg, lower, open
"""

from __future__ import annotations

import logging
import os

import numpy as np

TASKS = ("Lift", "Stack", "PickPlaceCan", "Door", "NutAssemblySquare")

PROPRIO_DIM = 50
OBS_DIM = PROPRIO_DIM + 7 + 7 + 2
# The Panda family for meta-training: Lift held out (it shares reach / grasp / lift with the training tasks).
SUITES = {"Panda5": {"train": ["Stack", "PickPlaceCan", "Door", "NutAssemblySquare"], "test": ["Lift"]}}


def suite_tasks(suite: str) -> dict[str, list[str]]:
    """{"train": [...], "test": [...]} for a named family, or a comma list of tasks (all for training)."""
    if suite in SUITES:
        return {k: list(v) for k, v in SUITES[suite].items()}
    names = [n.strip() for n in suite.split(",") if n.strip()]
    unknown = [n for n in names if n not in TASKS]
    if unknown or not names:
        raise ValueError(f"unknown robosuite task(s) {unknown or suite!r}; suites: {sorted(SUITES)}, tasks: {TASKS}")
    return {"train": names, "test": []}


_MAX_STEPS = {"Lift": 300, "Stack": 300, "PickPlaceCan": 400, "Door": 300, "NutAssemblySquare": 400}

_POS_GAIN = 10.0
_ROT_GAIN = 2.0
_POS_I_GAIN = 1.0
_OPEN, _CLOSE = -1.0, 1.0
_DOWN = np.array([0.0, 0.0, -1.0])
_NUT_MIN_YAW = np.radians(105.0)
_Q7_SAFE = 2.5  # rad; the Panda's wrist joint stops at +-2.9
_Q7_STOP = 2.75  # rad; the nut's carrying turn stops here
_Q7_PER_YAW = 1.2  # measured: q7 moves ~1.15 rad the other way per rad of top-down hand yaw


class _DropBelowError(logging.Filter):
    """Drops robosuite's INFO / WARNING console spam (macros file, optional robot packages, controller loads)."""

    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno >= logging.ERROR


def _quiet_robosuite() -> None:
    # A filter survives the `setLevel` robosuite's logger calls on import; add it once, before the import.
    logger = logging.getLogger("robosuite_logs")
    if not any(isinstance(f, _DropBelowError) for f in logger.filters):
        logger.addFilter(_DropBelowError())


# ----------------------------------------------------------------------------------------------- rotations


def _quat_xyzw_to_mat(q: np.ndarray) -> np.ndarray:
    x, y, z, w = np.asarray(q, dtype=np.float64) / max(np.linalg.norm(q), 1e-12)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _log_rot(r: np.ndarray) -> np.ndarray:
    """Axis-angle vector (angle in [0, pi]) of a rotation matrix."""
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-6:
        return np.zeros(3)
    if angle > np.pi - 1e-3:  # near pi: the axis from the symmetric part
        axis = np.sqrt(np.clip((np.diag(r) + 1.0) / 2.0, 0.0, None))
        i = int(np.argmax(axis))
        signs = np.sign(r[i] + r[:, i])
        signs[i] = 1.0
        axis = axis * signs
        return axis / np.linalg.norm(axis) * angle
    vee = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return vee / (2.0 * np.sin(angle)) * angle


def _rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _frame(x_axis: np.ndarray, z_axis: np.ndarray) -> np.ndarray:
    """Rotation whose columns are x, y = z cross x, z (x is re-orthogonalised against z)."""
    z = z_axis / np.linalg.norm(z_axis)
    x = x_axis - np.dot(x_axis, z) * z
    x = x / np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _yaw_of(r: np.ndarray, axis: int = 0) -> float:
    return float(np.arctan2(r[1, axis], r[0, axis]))


def _wrap(angle: float, period: float = 2 * np.pi) -> float:
    """Angle wrapped into [-period/2, period/2)."""
    return float((angle + period / 2.0) % period - period / 2.0)


def _top_down(closing_yaw: float) -> np.ndarray:
    """Grip-site rotation pointing straight down with the fingers closing along `closing_yaw` (world)."""
    return _frame(np.array([np.cos(closing_yaw), np.sin(closing_yaw), 0.0]), _DOWN)


# ----------------------------------------------------------------------------------------------- adapter


class RobosuiteAdapter:
    """One robosuite Panda task, a seeded placement per episode, with its scripted expert."""

    obs_dim = OBS_DIM
    act_dim = 7
    control_rate_hz = 20.0

    def __init__(self, task: str) -> None:
        if task not in TASKS:
            raise ValueError(f"unknown robosuite task {task!r}; tasks: {TASKS}")
        os.environ.setdefault("MUJOCO_GL", "egl")
        _quiet_robosuite()
        import robosuite as suite
        from robosuite.controllers import load_composite_controller_config

        self.task = task
        self.max_steps = _MAX_STEPS[task]
        self.act_low = -np.ones(self.act_dim, dtype=np.float32)
        self.act_high = np.ones(self.act_dim, dtype=np.float32)
        ctrl = load_composite_controller_config(controller="BASIC", robot="Panda")
        self.env = suite.make(
            task,
            robots="Panda",
            controller_configs=ctrl,
            has_renderer=False,
            has_offscreen_renderer=False,
            use_camera_obs=False,
            use_object_obs=True,
            control_freq=int(self.control_rate_hz),
            horizon=self.max_steps + 10,  # the adapter enforces max_steps; keep robosuite's `done` out of the way
            hard_reset=False,
            ignore_done=True,
            seed=0,
        )
        self.sim = self.env.sim
        self._site_id = self.env.robots[0].eef_site_id["right"]
        self._q7_addr = self.sim.model.get_joint_qpos_addr("robot0_joint7")
        self._setup_task_refs()
        self.steps = 0
        self._expert_reset()

    # ------------------------------------------------------------------ task references / observation

    def _body(self, name: str) -> int:
        return self.sim.model.body_name2id(name)

    def _setup_task_refs(self) -> None:
        """Body ids of objects A / B (B may instead be a fixed target pose, or absent)."""
        env, t = self.env, self.task
        self._b_id: int | None = None
        self._b_fixed: np.ndarray | None = None
        if t == "Lift":
            self._a_id = self._body(env.cube.root_body)
        elif t == "Stack":
            self._a_id, self._b_id = self._body(env.cubeA.root_body), self._body(env.cubeB.root_body)
        elif t == "PickPlaceCan":
            idx = env.object_id  # single_object_mode 2: the Can
            self._a_id = env.obj_body_id[env.objects[idx].name]
            self._b_fixed = np.array(env.target_bin_placements[idx], dtype=np.float64)
        elif t == "Door":
            self._a_id, self._b_id = env.object_body_ids["latch"], env.object_body_ids["door"]
        else:  # NutAssemblySquare
            self._a_id, self._b_id = env.obj_body_id[env.nuts[0].name], self._body("peg1")

    def _pose(self, body_id: int) -> tuple[np.ndarray, np.ndarray]:
        pos = np.array(self.sim.data.body_xpos[body_id])
        w, x, y, z = self.sim.data.body_xquat[body_id]
        return pos, np.array([x, y, z, w])

    def _obs(self, raw: dict) -> np.ndarray:
        out = np.zeros(self.obs_dim, dtype=np.float64)
        out[:PROPRIO_DIM] = raw["robot0_proprio-state"]
        a_pos, a_quat = self._pose(self._a_id)
        out[50:53], out[53:57] = a_pos, a_quat
        if self._b_id is not None:
            out[57:60], out[60:64] = self._pose(self._b_id)
        elif self._b_fixed is not None:
            out[57:60], out[60:64] = self._b_fixed, (0.0, 0.0, 0.0, 1.0)
        if self.task == "Door":
            out[64] = self.sim.data.qpos[self.env.hinge_qpos_addr]
            out[65] = self.sim.data.qpos[self.env.handle_qpos_addr]
        return out.astype(np.float32)

    # ------------------------------------------------------------------ EnvAdapter

    def reset(self, seed: int) -> np.ndarray:
        # The placement samplers and the robot's init noise hold a reference to `env.rng`: re-seed it in place.
        self.env.rng.bit_generator.state = np.random.default_rng(int(seed)).bit_generator.state
        raw = self.env.reset()
        self.steps = 0
        self._expert_reset()
        return self._obs(raw)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        if self.steps >= self.max_steps:
            raise RuntimeError(f"{self.task}: episode is over ({self.max_steps} steps); reset first")
        act = np.clip(np.asarray(action, dtype=np.float64).reshape(self.act_dim), -1.0, 1.0)
        raw, _, _, _ = self.env.step(act)
        self.steps += 1
        return self._obs(raw), bool(self.env._check_success())

    def expert_action(self, obs: np.ndarray) -> np.ndarray:
        del obs  # the scripted expert reads the simulator
        act = getattr(self, f"_expert_{self.task.lower()}")()
        self._phase_t += 1
        return np.clip(act, -1.0, 1.0).astype(np.float32)

    def close(self) -> None:
        self.env.close()

    # ------------------------------------------------------------------ expert helpers

    def _expert_reset(self) -> None:
        self._goto(0)
        self._mem: dict = {}

    def _goto(self, phase: int) -> None:
        self._phase, self._phase_t = phase, 0
        self._ierr = np.zeros(3)

    def _eef(self) -> np.ndarray:
        return np.array(self.sim.data.site_xpos[self._site_id])

    def _eef_rot(self) -> np.ndarray:
        return np.array(self.sim.data.site_xmat[self._site_id]).reshape(3, 3)

    def _rot_err(self, r_target: np.ndarray) -> float:
        return float(np.linalg.norm(_log_rot(r_target @ self._eef_rot().T)))

    def _act(
        self, target: np.ndarray, r_target: np.ndarray | None, grip: float, integ: bool = False, rot_max: float = 1.0
    ) -> np.ndarray:
        """P(+I) control of the grip site to `target` / `r_target`. The I term (reset on every phase change)
        removes the few-mm offset joint friction leaves when the commanded delta gets small."""
        err = target - self._eef()
        a = np.zeros(7)
        a[:3] = _POS_GAIN * err
        if integ and np.linalg.norm(err) < 0.02:
            self._ierr = self._ierr + err
            a[:3] += _POS_I_GAIN * self._ierr
        a[:3] = np.clip(a[:3], -1.0, 1.0)
        if r_target is not None:
            a[3:6] = np.clip(_ROT_GAIN * _log_rot(r_target @ self._eef_rot().T), -rot_max, rot_max)
        a[6] = grip
        return a

    def _grasp_yaw(self, obj_rot: np.ndarray, axis: int, period: float) -> float:
        """Closing yaw along the object's `axis` (mod `period`) nearest the gripper's current closing yaw (mod pi)."""
        cur = _yaw_of(self._eef_rot())
        d = _wrap(_yaw_of(obj_rot, axis) - cur, period)
        d = _wrap(d, np.pi)
        return cur + d

    def _pick(self, obj_pos: np.ndarray, r_grasp: np.ndarray, z_grasp: float, above: float = 0.08) -> np.ndarray | None:
        """Phases 0-2 of a top-down pick: hover, descend, close. Returns an action, or None once grasped."""
        eef = self._eef()
        if self._phase == 0:  # above the object, open, aligned
            target = np.array([obj_pos[0], obj_pos[1], z_grasp + above])
            if (
                np.linalg.norm((target - eef)[:2]) < 0.01
                and abs(target[2] - eef[2]) < 0.02
                and self._rot_err(r_grasp) < 0.08
            ) or self._phase_t > 60:
                self._goto(1)
            else:
                return self._act(target, r_grasp, _OPEN, integ=True)
        if self._phase == 1:  # straight down
            target = np.array([obj_pos[0], obj_pos[1], z_grasp])
            if np.linalg.norm(target - eef) < 0.008 or self._phase_t > 40:
                self._goto(2)
                self._mem["hold"] = eef.copy()
            else:
                return self._act(target, r_grasp, _OPEN, integ=True)
        if self._phase == 2:  # close in place
            if self._phase_t >= 12:
                self._goto(3)
                return None
            return self._act(self._mem["hold"], r_grasp, _CLOSE)
        return None

    # ------------------------------------------------------------------ experts

    def _expert_lift(self) -> np.ndarray:
        pos, quat = self._pose(self._a_id)
        if "r" not in self._mem:
            self._mem["r"] = _top_down(self._grasp_yaw(_quat_xyzw_to_mat(quat), 0, np.pi / 2))
        r = self._mem["r"]
        a = self._pick(pos, r, pos[2])
        if a is not None:
            return a
        target = self._eef().copy()
        target[:2] = self._mem["hold"][:2]
        target[2] = self._mem["hold"][2] + 0.2
        return self._act(target, r, _CLOSE)

    def _expert_stack(self) -> np.ndarray:
        env = self.env
        a_pos, a_quat = self._pose(self._a_id)
        b_pos, _ = self._pose(self._b_id)
        if "r" not in self._mem:
            yaw = self._grasp_yaw(_quat_xyzw_to_mat(a_quat), 0, np.pi / 2)
            to_b = b_pos[:2] - a_pos[:2]
            if np.linalg.norm(to_b) < 0.12:  # B is close: open the fingers across A->B, not onto B
                heading = float(np.arctan2(to_b[1], to_b[0]))
                yaw = max((yaw, yaw + np.pi / 2), key=lambda y: abs(np.sin(y - heading)))
                cur = _yaw_of(self._eef_rot())
                yaw = cur + _wrap(yaw - cur, np.pi)  # the fingers are symmetric: the nearer of yaw, yaw + pi
            self._mem["r"] = _top_down(yaw)
        r = self._mem["r"]
        a = self._pick(a_pos, r, a_pos[2])
        if a is not None:
            return a
        eef = self._eef()
        stacked_z = b_pos[2] + env.cubeB.size[2] + env.cubeA.size[2]
        if self._phase == 3:  # lift and carry A over B
            goal_a = np.array([b_pos[0], b_pos[1], stacked_z + 0.05])
            if np.linalg.norm((goal_a - a_pos)[:2]) < 0.006 and abs(goal_a[2] - a_pos[2]) < 0.02:
                self._goto(4)
            elif a_pos[2] < stacked_z + 0.03:  # lift first
                return self._act(eef + np.array([0, 0, goal_a[2] - a_pos[2]]), r, _CLOSE)
            else:
                return self._act(eef + goal_a - a_pos, r, _CLOSE)
        if self._phase == 4:  # lower A onto B
            goal_a = np.array([b_pos[0], b_pos[1], stacked_z + 0.004])
            if abs(goal_a[2] - a_pos[2]) < 0.004 or self._phase_t > 40:
                self._goto(5)
                self._mem["hold"] = eef.copy()
            else:
                return self._act(eef + goal_a - a_pos, r, _CLOSE)
        if self._phase == 5:  # release
            if self._phase_t >= 10:
                self._goto(6)
            else:
                return self._act(self._mem["hold"], r, _OPEN)
        return self._act(self._mem["hold"] + np.array([0, 0, 0.1]), r, _OPEN)

    def _expert_pickplacecan(self) -> np.ndarray:
        pos, _ = self._pose(self._a_id)
        if "r" not in self._mem:  # a cylinder: keep the current closing yaw
            self._mem["r"] = _top_down(_yaw_of(self._eef_rot()))
        r = self._mem["r"]
        a = self._pick(pos, r, pos[2] + 0.01, above=0.1)
        if a is not None:
            return a
        eef = self._eef()
        # The quadrant's centre is out of reach at carrying height: aim 6 cm inside its robot-side corner.
        lo = self.env.bin2_pos[:2]  # the Can's quadrant spans [lo, lo + bin_size / 2]
        drop = np.array([lo[0] + 0.06, lo[1] + 0.06, 1.0])
        if self._phase == 3:  # lift straight up, then carry
            if eef[2] < 0.95 and np.linalg.norm((drop - eef)[:2]) > 0.05:
                return self._act(np.array([eef[0], eef[1], drop[2]]), r, _CLOSE)
            if np.linalg.norm(drop - eef) < 0.015:
                self._goto(4)
                self._mem["hold"] = eef.copy()
            else:
                return self._act(drop, r, _CLOSE)
        if self._phase == 4:  # release
            if self._phase_t >= 10:
                self._goto(5)
            else:
                return self._act(self._mem["hold"], r, _OPEN)
        return self._act(self._mem["hold"] + np.array([0, 0, 0.1]), r, _OPEN)

    def _expert_door(self) -> np.ndarray:
        # The lever (latch body frame L) sticks out along +x_L on the -y_L (robot) side of the panel and turns
        # about y_L; a positive angle presses its tip down. The hand is horizontal, pointing into the door
        # (site z = +y_L), fingers closing across the lever's height (site x = -+z_L).
        env = self.env
        l_pos = np.array(self.sim.data.body_xpos[self._a_id])
        l_rot = np.array(self.sim.data.body_xmat[self._a_id]).reshape(3, 3)
        d_rot = np.array(self.sim.data.body_xmat[self._b_id]).reshape(3, 3)
        lever = float(self.sim.data.qpos[env.handle_qpos_addr])
        if "g" not in self._mem:  # the grasp rotation in L, the closing sign nearest the current hand
            cands = [_frame(np.array([0.0, 0.0, s]), np.array([0.0, 1.0, 0.0])) for s in (-1.0, 1.0)]
            self._mem["g"] = min(cands, key=lambda g: self._rot_err(l_rot @ g))
        g = self._mem["g"]
        grasp = np.array([0.10, -0.10, 0.0])

        def pose(angle: float, offset: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            r = l_rot @ _rot_y(angle - lever)  # the lever frame turned to `angle`
            return l_pos + r @ (grasp + offset), r @ g

        eef = self._eef()
        if self._phase == 0:  # in front of the lever
            target, r = pose(lever, np.array([0.0, -0.08, 0.0]))
            if (np.linalg.norm(target - eef) < 0.01 and self._rot_err(r) < 0.08) or self._phase_t > 80:
                self._goto(1)
            else:
                return self._act(target, r, _OPEN)
        if self._phase == 1:  # slide the fingers around it
            target, r = pose(lever, np.zeros(3))
            if np.linalg.norm(target - eef) < 0.008 or self._phase_t > 40:
                self._goto(2)
            else:
                return self._act(target, r, _OPEN)
        if self._phase == 2:  # close
            target, r = pose(lever, np.zeros(3))
            if self._phase_t >= 10:
                self._goto(3)
            else:
                return self._act(target, r, _CLOSE)
        press = min(lever + 0.3, 1.35)
        if self._phase == 3:  # press the lever down, rolling the hand with it
            target, r = pose(press, np.zeros(3))
            if lever > 1.15:
                self._goto(4)
            else:
                return self._act(target, r, _CLOSE)
        # pull along the panel's outward normal (-y of the door body), keeping the lever pressed
        target, r = pose(min(lever + 0.1, 1.35), np.zeros(3))
        return self._act(target - d_rot[:, 1] * 0.1, r, _CLOSE)

    def _plan_nut_turn(self, n_rot: np.ndarray) -> float:
        """The hand's yaw turn while carrying the nut, once grasped.

        Placing with the handle pointing away (+x) puts the hand out of reach, so the nut is turned until the handle
        points at least `_NUT_MIN_YAW` off +x, either way round. A +yaw turn of the hand moves the wrist joint q7 by
        about -_Q7_PER_YAW times as much: take the nearer way unless that would drive q7 past +-_Q7_SAFE; no turn
        at all if neither way fits (a turn near pi or more would be taken the short way round by the controller).
        """
        psi = _yaw_of(n_rot)
        if abs(psi) >= _NUT_MIN_YAW:
            return 0.0
        near = float(np.copysign(_NUT_MIN_YAW, psi)) - psi
        far = near - float(np.copysign(2 * _NUT_MIN_YAW, near))
        q7 = float(self.sim.data.qpos[self._q7_addr])
        for turn in (near, far):
            if abs(q7 - _Q7_PER_YAW * turn) < _Q7_SAFE and abs(turn) < np.pi - 0.2:
                return turn
        return 0.0

    def _expert_nutassemblysquare(self) -> np.ndarray:
        # Grasp the handle (centre 0.054 m along the nut's x; grasped at 0.062 so the fingers clear the ring) top-down,
        # the fingers closing along the nut's y; carry the nut's centre over the peg (turning the handle away from
        # pointing out of reach), lower it around the peg, release, back off.
        n_pos, n_quat = self._pose(self._a_id)
        n_rot = _quat_xyzw_to_mat(n_quat)
        peg = np.array(self.sim.data.body_xpos[self._b_id])
        handle = n_pos + n_rot @ np.array([0.062, 0.0, 0.0])  # the handle spans 0.029..0.079: clear the ring
        if "r" not in self._mem:
            self._mem["r"] = _top_down(self._grasp_yaw(n_rot, 1, np.pi))
        a = self._pick(handle, self._mem["r"], handle[2] + 0.004)
        if a is not None:
            return a
        eef = self._eef()
        if "turn" not in self._mem:
            self._mem["turn"] = _top_down(_yaw_of(self._eef_rot()) + self._plan_nut_turn(n_rot))
        q7 = float(self.sim.data.qpos[self._q7_addr])
        if abs(q7) > _Q7_STOP and "frozen" not in self._mem:  # the wrist is nearly at its stop: turn no further
            self._mem["frozen"] = self._mem["turn"] = _top_down(_yaw_of(self._eef_rot()))
        r = self._mem["turn"]
        table_z = self.env.table_offset[2]
        if self._phase == 3:  # lift clear of the peg, carry the nut's centre over it
            goal = np.array([peg[0], peg[1], table_z + 0.16])
            if n_pos[2] > table_z + 0.15:
                self._mem["lifted"] = True  # once clear, carry on even if the nut sags a little
            if not self._mem.get("lifted"):  # straight up (turning slowly)
                hold = self._mem["hold"]
                up = np.array([hold[0], hold[1], eef[2] + table_z + 0.18 - n_pos[2]])
                return self._act(up, r, _CLOSE, integ=True, rot_max=0.3)
            if np.linalg.norm((goal - n_pos)[:2]) > 0.005 or self._rot_err(r) > 0.1:
                return self._act(eef + goal - n_pos, r, _CLOSE, integ=True, rot_max=0.3)
            self._goto(4)
        if self._phase == 4:  # lower around the peg
            goal = np.array([peg[0], peg[1], table_z + 0.03])
            if n_pos[2] < table_z + 0.035 or self._phase_t > 50:
                self._goto(5)
                self._mem["hold"] = eef.copy()
            else:
                return self._act(eef + goal - n_pos, r, _CLOSE, integ=True)
        if self._phase == 5:  # release
            if self._phase_t >= 8:
                self._goto(6)
            else:
                return self._act(self._mem["hold"], r, _OPEN)
        return self._act(self._mem["hold"] + np.array([0, 0, 0.15]), r, _OPEN)
