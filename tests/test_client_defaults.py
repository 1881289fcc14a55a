"""An `ActClient` is secure by default: made without the robot's reply key it accepts any reply on the act key, a
forger's included, so it warns once (UnsignedRepliesWarning, at the caller's line) unless told `unsigned=True`.
A real dmil-server and real Zenoh sessions on 127.0.0.1."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from dmil_deploy.client import ActClient, UnsignedRepliesWarning, open_session

pytestmark = pytest.mark.server

ROBOT = "arm-defaults"


@pytest.fixture(scope="module")
def server(tiny_server):
    return tiny_server  # conftest: a real dmil-server with a small bundle


@pytest.fixture(scope="module")
def key(server) -> str:
    return server.client.register(ROBOT)["reply_key"]


@pytest.fixture
def session(server):
    s = open_session([server.zenoh_endpoint])
    yield s
    s.close()


def unsigned_warnings(make) -> tuple[list[warnings.WarningMessage], ActClient]:
    """The UnsignedRepliesWarnings emitted while `make()` builds a client and the client acts twice."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")  # every emission, not once per line
        client = make()
        for _ in range(2):
            assert client.act(np.zeros(3, np.float32)).fresh
    client.close()
    return [w for w in caught if issubclass(w.category, UnsignedRepliesWarning)], client


def test_a_client_without_the_reply_key_warns_once_at_the_callers_line(session, key) -> None:
    caught, client = unsigned_warnings(lambda: ActClient(session, ROBOT, timeout=1.0))
    assert len(caught) == 1, [str(w.message) for w in caught]
    assert caught[0].filename == __file__  # stacklevel: the line that made the client, not the library's
    assert "reply_key" in str(caught[0].message) and ROBOT in str(caught[0].message)
    assert client.stats.fresh == 2  # it still works: the warning is about trust, not function


def test_each_unsigned_client_warns_once(session, key) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        clients = [ActClient(session, ROBOT, timeout=1.0) for _ in range(2)]
    for client in clients:
        client.close()
    assert sum(issubclass(w.category, UnsignedRepliesWarning) for w in caught) == 2


def test_a_client_with_the_reply_key_does_not_warn(session, key) -> None:
    caught, client = unsigned_warnings(lambda: ActClient(session, ROBOT, timeout=1.0, reply_key=key))
    assert caught == [] and client.stats.forged == 0


def test_unsigned_true_opts_out_of_the_warning(session, key) -> None:
    caught, _ = unsigned_warnings(lambda: ActClient(session, ROBOT, timeout=1.0, unsigned=True))
    assert caught == []


def test_a_reply_key_and_unsigned_together_are_refused(session, key) -> None:
    with pytest.raises(ValueError, match="unsigned=True with a reply_key"):
        ActClient(session, ROBOT, reply_key=key, unsigned=True)


def test_the_warning_is_a_user_warning_that_filters_can_name() -> None:
    assert issubclass(UnsignedRepliesWarning, UserWarning)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UnsignedRepliesWarning)  # what a deployment that must never run unsigned sets
        with pytest.raises(UnsignedRepliesWarning):
            ActClient(None, ROBOT, spec={})  # warns before it touches the session or the spec
