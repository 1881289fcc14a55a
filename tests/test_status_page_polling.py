"""The operator page keeps polling whatever one reply of its feed holds, and never shows an older reply over a newer
one. The page is served through a real HTTP proxy on 127.0.0.1 in front of a real `dmil-server` (as a lab's reverse
proxy would stand), which the test can make answer the feed (GET /ui/live) with a page that is not JSON, with JSON
the page cannot draw, or late. In a real headless Chromium (tests/page_browser.py: skipped where it is not
installed, failed in CI); and, without a browser, node's syntax check of the page's script."""

from __future__ import annotations

import http.client
import shutil
import subprocess
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib.resources import files

import pytest
from page_browser import card_text, click, enter_token, fresh_page, q, until
from server_harness import ServerProcess

pytestmark = pytest.mark.server

HOP_BY_HOP = {"connection", "keep-alive", "transfer-encoding", "host", "content-length"}
NOT_JSON = b"<html><body>502 Bad Gateway (the proxy's own page)</body></html>"
UNDRAWABLE = b'{"server": {}, "robots": [null]}'  # JSON, but no robot in it: drawing it throws


class FeedProxy:
    """A forwarding HTTP proxy. `bad_feed`: what it answers the feed instead of the server's reply (None: the
    reply). `hold()`: the next feed reply is fetched from the server at once and sent only on `release()`."""

    def __init__(self, upstream_port: int) -> None:
        self.upstream_port = upstream_port
        self.bad_feed: bytes | None = None
        self.bad_sent = threading.Event()
        self.holding = False
        self.held, self.released = threading.Event(), threading.Event()
        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), self.handler())
        self.httpd.daemon_threads = True
        threading.Thread(target=self.httpd.serve_forever, daemon=True).start()
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"

    def hold(self) -> None:
        self.held.clear()
        self.released.clear()
        self.holding = True

    def release(self) -> None:
        self.released.set()

    def close(self) -> None:
        self.released.set()
        self.httpd.shutdown()
        self.httpd.server_close()

    def forward(self, method: str, path: str, headers: dict[str, str], body: bytes):
        conn = http.client.HTTPConnection("127.0.0.1", self.upstream_port, timeout=10)
        try:
            conn.request(method, path, body=body or None, headers=headers)
            reply = conn.getresponse()
            return reply.status, [(k, v) for k, v in reply.getheaders() if k.lower() not in HOP_BY_HOP], reply.read()
        finally:
            conn.close()

    def answer(self, method: str, path: str, headers: dict[str, str], body: bytes):
        """The server's reply to the request, or what the test made the proxy answer instead."""
        feed = method == "GET" and path == "/ui/live"
        if feed and self.bad_feed is not None:
            self.bad_sent.set()
            return 200, [("Content-Type", "text/html")], self.bad_feed
        reply = self.forward(method, path, headers, body)
        if feed and self.holding:
            self.holding = False
            self.held.set()
            self.released.wait(timeout=30)
        return reply

    def handler(self) -> type[BaseHTTPRequestHandler]:
        proxy = self

        class Handler(BaseHTTPRequestHandler):
            def relay(self) -> None:
                body = self.rfile.read(int(self.headers.get("Content-Length") or 0))
                headers = {k: v for k, v in self.headers.items() if k.lower() not in HOP_BY_HOP}
                status, reply_headers, payload = proxy.answer(self.command, self.path, headers, body)
                self.send_response(status)
                for key, value in reply_headers:
                    self.send_header(key, value)
                self.send_header("Content-Length", str(len(payload)))
                self.end_headers()
                self.wfile.write(payload)

            do_GET = do_POST = do_PUT = do_DELETE = relay

            def log_message(self, *args) -> None:  # the test's output stays the test's
                pass

        return Handler


@pytest.fixture(scope="module")
def server(tiny_bundle, tmp_path_factory):
    srv = ServerProcess([tiny_bundle], tmp_path_factory.mktemp("polling") / "s").wait_ready()
    yield srv
    srv.stop()


@pytest.fixture
def proxy(server):
    fronted = FeedProxy(server.http_port)
    yield fronted
    fronted.close()


@pytest.fixture
def page(browser, proxy):
    """The page through the proxy, freshly opened in a tab without a token."""
    return fresh_page(browser, proxy.url)


def banner(driver) -> str:
    node = q(driver, "#banner")[0]
    return node.text if node.is_displayed() else ""


@pytest.mark.parametrize(("bad", "why"), [(NOT_JSON, "200 not_json"), (UNDRAWABLE, "Cannot show the robots")])
def test_a_feed_reply_that_cannot_be_shown_does_not_stop_the_page(page, server, proxy, bad, why) -> None:
    robot = f"arm-after-{len(bad)}"
    until(lambda: q(page, "#updated")[0].text.startswith("updated"), what="a first reply drawn")
    proxy.bad_feed = bad
    assert proxy.bad_sent.wait(timeout=10), "the page did not poll"
    until(lambda: why in banner(page), what=f"the banner to say {why!r}")
    proxy.bad_feed = None
    server.client.register(robot, "tiny")
    until(lambda: card_text(page, robot, "h2") == robot, what="the page to poll on and show a new robot")
    assert banner(page) == ""


def test_a_late_reply_is_not_drawn_over_a_newer_one(page, server, proxy) -> None:
    server.client.register("arm-order", "tiny")
    enter_token(page)
    until(lambda: card_text(page, "arm-order", ".state") == "serving", what="the robot serving")
    page.execute_script(  # every state the card is drawn with, in order
        "window.__states = []; const card = document.querySelector('article[data-robot=\"arm-order\"]');"
        "new MutationObserver(() => window.__states.push(card.dataset.state))"
        ".observe(card, {attributes: true, attributeFilter: ['data-state']});"
    )
    proxy.hold()  # the loop's next poll reads "serving" now, and its reply comes after the stop's own poll
    assert proxy.held.wait(timeout=10), "the page did not poll"
    click(page, "arm-order", "button.stop")
    until(lambda: card_text(page, "arm-order", ".state") == "stopped", what="the stop's poll drawn")
    drawn = len(page.execute_script("return window.__states"))
    proxy.release()
    until(lambda: len(page.execute_script("return window.__states")) >= drawn + 2, what="the loop polling again")
    states = page.execute_script("return window.__states")
    assert "serving" not in states[states.index("stopped") :], states


def test_the_page_script_parses() -> None:
    """Without a browser: a syntax error would leave the page blank (node's check; CI's machine has node)."""
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed")
    script = files("server").joinpath("ui", "app.js")
    checked = subprocess.run([node, "--check", str(script)], capture_output=True, text=True, timeout=60)
    assert checked.returncode == 0, checked.stderr
