"""Who serves whom on a shared Zenoh network, from the liveliness tokens (docs/protocol.md, docs/deployment.md):
a server that is up holds `server_key(server_id)`, and one token `owner_key(robot_id, server_id)` per robot it
serves. Zenoh withdraws a session's tokens when it closes or its link drops, so the listing shows what is up now.
Needs eclipse-zenoh only (the `client` extra).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from dmil_deploy.protocol import owner_key, owner_of, server_key, server_of

__all__ = ["Fleet", "fleet", "owners", "servers"]


@dataclass
class Fleet:
    servers: list[str]  # server ids that are up
    robots: dict[str, list[str]] = field(default_factory=dict)  # robot id -> the servers that own it (one)

    def describe(self) -> str:
        """The listing as text: the servers, then one line per robot and its owner."""
        lines = [f"servers up ({len(self.servers)}): {', '.join(self.servers) or 'none'}"]
        width = max((len(r) for r in self.robots), default=0)
        lines += [f"{robot:<{width}}  {', '.join(owners)}" for robot, owners in sorted(self.robots.items())]
        return "\n".join(lines)


def _token_keys(session, selector: str, timeout: float) -> set[str]:
    """The keys of the liveliness tokens matching `selector` (a token is listed once per route: deduplicated)."""
    return {str(reply.ok.key_expr) for reply in session.liveliness().get(selector, timeout=timeout) if reply.ok}


def servers(session, timeout: float = 2.0) -> list[str]:
    """The ids of the servers that are up."""
    return sorted(filter(None, map(server_of, _token_keys(session, server_key("*"), timeout))))


def owners(session, robot_id: str, timeout: float = 2.0) -> set[str]:
    """The ids of the servers holding this robot's owner token."""
    return {owner[1] for owner in map(owner_of, _token_keys(session, owner_key(robot_id, "*"), timeout)) if owner}


def fleet(session, timeout: float = 2.0) -> Fleet:
    """The servers that are up and which server owns which robot."""
    robots: dict[str, list[str]] = {}
    for owner in sorted(filter(None, map(owner_of, _token_keys(session, owner_key("*", "*"), timeout)))):
        robots.setdefault(owner[0], []).append(owner[1])
    return Fleet(servers(session, timeout), robots)
