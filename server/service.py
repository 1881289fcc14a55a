"""The server's use cases: register, adapt, roll back, stop, resume and delete a robot. Each is validate -> claim ->
work -> install, and each rule lives once: the model binding and the set-aside check in the registry, the claim
on the Zenoh network here, one adaptation per robot in `Robot.adapting_claim`, the demonstrations validated once
(`validate_demos`) before anything is registered, and the policy that serves checked before it is installed. The
routes (server/app.py) only translate HTTP to these calls; blocking work (files, locks, the network) runs off the
event loop."""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from typing import Any

from dmil_deploy.data.demos import Demo
from dmil_deploy.deploy.adaptation import clips_actions, validate_demos
from dmil_deploy.deploy.bundle import Bundle
from dmil_deploy.protocol import hold_action
from dmil_deploy.settings import AdaptSettings, InputError
from server.adaptation import AdaptationPool
from server.errors import ServerError, refused
from server.metrics import Metrics
from server.registry import Registry, Robot, check_robot_id
from server.zenoh_io import ZenohServer

log = logging.getLogger("dmil.server")


async def in_thread(fn: Callable, *args):
    """Lifecycle operations write files, wait for a robot's lock or for the network: off the event loop."""
    return await asyncio.get_running_loop().run_in_executor(None, fn, *args)


class RobotService:
    def __init__(
        self, registry: Registry, zenoh: ZenohServer, pool: AdaptationPool, metrics: Metrics, backend: str
    ) -> None:
        self.registry, self.zenoh, self.pool, self.metrics, self.backend = registry, zenoh, pool, metrics, backend

    async def register(self, robot_id: str, model: str | None) -> tuple[Robot, bool]:
        """Register (or find) a robot and serve it. A robot new here is claimed on the Zenoh network first: one
        that another server owns is refused (409 owned_elsewhere, naming it), and nothing changes."""
        check_robot_id(robot_id)  # before a key is built from it
        if robot_id not in self.registry.robots:
            await in_thread(claim_on_network, self.zenoh, robot_id)
        try:
            robot, created = await in_thread(self.registry.register, robot_id, model)
        except Exception:
            self.zenoh.release(robot_id)  # the claim, unless the robot is served here (a concurrent registration)
            raise
        self.zenoh.serve(robot)
        return robot, created

    async def adapt(self, robot_id: str, model: str | None, demos: list[Demo], settings: AdaptSettings) -> dict:
        """Validate the request and the demonstrations (before anything is registered), claim the robot, adapt
        in the worker, check the policy that will serve, install it. Anything refused or failed leaves the
        previous policy serving; for a registered robot it is also kept for the operator page (server/live.py)."""
        try:
            return await self._adapt(robot_id, model, demos, settings)
        except ServerError as err:
            robot = self.registry.robots.get(robot_id) if isinstance(robot_id, str) else None
            if robot is not None:
                robot.live.error(err.code, err.detail, "adapt")
            raise

    async def _adapt(self, robot_id: str, model: str | None, demos: list[Demo], settings: AdaptSettings) -> dict:
        check_robot_id(robot_id)
        if robot_id in self.registry.robots:
            self.registry.serving(robot_id)  # a robot set aside at start-up must be deleted first
        name = self.registry.model_for(robot_id, model)
        bundle = self.registry.models[name]
        try:
            checked, clipped = validate_demos(bundle, demos, clips_actions(bundle, settings))
        except InputError as err:
            raise refused(err) from err
        robot, _ = await self.register(robot_id, name)
        with robot.adapting_claim():
            start = time.perf_counter()
            version, report = await self._adapt_and_install(robot, bundle, checked, settings, clipped)
        self.metrics.adaptation("ok", time.perf_counter() - start)
        return {"robot_id": robot_id, "model": name, "version": version, "report": report, "reply_key": robot.reply_key}

    async def _adapt_and_install(
        self, robot: Robot, bundle: Bundle, demos: list[Demo], settings: AdaptSettings, clipped: int
    ) -> tuple[int, dict[str, Any]]:
        """Adapt from `bundle` (what the robot's model name served when the request came): installed, the robot
        serves a policy of that bundle, whichever it served before."""
        try:
            policy, weights = await self.pool.adapt(bundle, demos, settings, clipped, self.backend)
            report = policy.report.to_dict()  # install persists it as strict JSON (no NaN), or installs nothing
            version = await in_thread(self.registry.install, robot, policy, weights, report)
            self.zenoh.recorder.changed(robot, "adapted")  # a recorded episode holds one policy's acts
        except InputError as err:
            self.metrics.adaptation("refused" if err.code == "diverged" else "rejected")
            raise refused(err) from err
        except ServerError:
            self.metrics.adaptation("failed")
            raise
        except Exception:
            self.metrics.adaptation("failed")
            log.exception("adaptation of robot %s failed; the previous policy keeps serving", robot.robot_id)
            raise ServerError(
                500, "adaptation_failed", "adaptation failed; the previous policy keeps serving"
            ) from None
        return version, report

    async def rollback(self, robot_id: str, version: int) -> Robot:
        robot = self.registry.serving(robot_id)
        await in_thread(self.registry.rollback, robot, version)
        self.zenoh.recorder.changed(robot, "rollback")
        return robot

    async def set_stopped(self, robot_id: str, stopped: bool) -> Robot:
        """Stopped: the robot gets its hold action (with "stopped": true) until resumed."""
        robot = self.registry.serving(robot_id)
        if not stopped:  # a robot whose model was unloaded (with force) holds until it is loaded again
            self.registry.model_for(robot_id, None)
        await in_thread(self.apply_stopped, robot, stopped)
        return robot

    def apply_stopped(self, robot: Robot, stopped: bool = True) -> None:
        """Stop or resume the robot (blocking: persisted first); stopped, it holds from its next act on."""
        self.registry.set_stopped(robot, stopped)
        self.zenoh.recorder.changed(robot, "stopped" if stopped else "resumed")
        if stopped:  # what it is sent from now on; resumed, --max-action-delta ramps its motion up from rest
            with robot.act_lock:  # an act reply in flight re-reads `stopped` under it and sends the hold instead
                if robot.last_action is not None:  # none yet: the next act holds at the robot's own readings
                    robot.last_action = hold_action(robot.active.bundle.spec, robot.last_action)

    async def rebind(self, robot_id: str, model: str | None) -> Robot:
        """Serve a registered robot the base of the bundle its model name serves now (PUT with "rebind": true)."""
        robot = self.registry.serving(robot_id)
        await in_thread(self.registry.rebind, robot, model)
        self.zenoh.recorder.changed(robot, "rebind")
        return robot

    async def delete(self, robot_id: str) -> None:
        robot = self.registry.robot(robot_id)
        await in_thread(self.registry.delete, robot)
        self.zenoh.recorder.changed(robot, "deleted")
        await in_thread(self.zenoh.unserve, robot)  # waits for the network to see the robot go


def claim_on_network(zs: ZenohServer, robot_id: str) -> None:
    """Make this server the robot's owner on the Zenoh network, or refuse: another server owns it (409), or this
    server has lost the router it would see the others through (503)."""
    if not zs.sees_the_fleet():
        raise ServerError(
            503, "no_router",
            f"this server has lost its Zenoh router, so it cannot tell whether another server owns robot {robot_id!r}: "
            "try again when the router is back",
        )  # fmt: skip
    owner = zs.claim(robot_id)
    if owner is not None:
        raise ServerError(
            409, "owned_elsewhere",
            f"robot {robot_id!r} is served by server {owner!r}: to move it, DELETE it there, then register it here",
        )  # fmt: skip


def serve_restored(registry: Registry, zs: ZenohServer) -> None:
    """Serve every robot restored from the state directory, except one that another server owns now (it moved
    there while this server was down): that one is set aside, so that it is never served twice."""
    for robot in registry.robots.values():
        owner = zs.claim(robot.robot_id)
        if owner is None:
            zs.serve(robot)
            continue
        robot.failure = f"server {owner!r} serves it now (it was registered there while this server was down)"
        log.warning("robot %r set aside (state: failed): %s; DELETE it here to drop this copy", robot.robot_id,
                    robot.failure)  # fmt: skip
