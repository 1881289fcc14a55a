"""The operator page (GET /, docs/status-page.md) in a real headless Chromium driven by Selenium, against a real
`dmil-server` on 127.0.0.1 with real robots: the page lists them, shows a new version and its report without a
reload, fills the skill strip while a client acts, and its buttons (rollback, stop, resume, delete, adapt from a
file) call the API with the operator's token and are refused without it. Also: the headers (CSP and the rest), the
read rule of `--reads robots`, and that markup from a model name, a report or an error is shown as text.

Needs Debian's `chromium` and `chromium-driver` (`apt-get install -y chromium chromium-driver`; .ci/run installs
them in CI) and selenium (the dev extra). Without them the browser tests are skipped here, and fail in CI."""

from __future__ import annotations

import json
import shutil
import threading
import time
import urllib.request

import numpy as np
import pytest
from page_browser import card_text, click, enter_token, fresh_page, q, until
from server_harness import TOKEN, ServerProcess, http, npz_bytes
from serving import tiny_demo

from dmil_deploy.client import ActClient, open_session

pytestmark = pytest.mark.server

MARKUP = '<img src=x onerror="window.__xss=1"><script>window.__xss=2</script>'  # a model name carrying markup


@pytest.fixture(scope="module")
def markup_bundle(tiny_bundle, tmp_path_factory) -> str:
    """The tiny bundle again, its spec naming it with markup: the name reaches the page as the robot's model."""
    path = tmp_path_factory.mktemp("markup") / "named"
    shutil.copytree(tiny_bundle, path)
    spec = json.loads((path / "spec.json").read_text())
    (path / "spec.json").write_text(json.dumps({**spec, "name": MARKUP}))
    return str(path)


@pytest.fixture(scope="module")
def server(tiny_bundle, markup_bundle, tmp_path_factory):
    srv = ServerProcess([tiny_bundle, markup_bundle], tmp_path_factory.mktemp("page") / "s").wait_ready()
    yield srv
    srv.stop()


@pytest.fixture
def page(browser, server):
    """The page, freshly opened in a tab without a token."""
    return fresh_page(browser, server.url)


# ---------------------------------------------------------------------------------------------------- what it shows


def test_the_page_lists_a_robot_and_shows_a_new_version_and_its_report_without_a_reload(page, server) -> None:
    server.client.register("arm-show", "tiny")
    until(lambda: card_text(page, "arm-show", "h2") == "arm-show", what="the robot's card")
    assert card_text(page, "arm-show", ".state") == "serving"
    facts = card_text(page, "arm-show", "dl.facts")
    assert "tiny" in facts and "generic/1" in facts and "v0 (base)" in facts
    page.execute_script("window.__notReloaded = true")
    out = server.client.adapt("arm-show", [tiny_demo(1)])
    assert out["version"] == 1
    until(lambda: "v1" in card_text(page, "arm-show", "dl.facts"), what="version 1 on the page")
    until(lambda: q(page, 'article[data-robot="arm-show"] tr[data-version="1"]'), what="the history row of v1")
    row = card_text(page, "arm-show", 'tr[data-version="1"]')
    report = out["report"]
    js = lambda expr, value: page.execute_script(f"return arguments[0].{expr}", value)  # noqa: E731
    assert "1 demo, 30 steps" in row and f"{js('toFixed(2)', report['wall_time_s'])} s" in row, row
    for level in ("high", "low"):  # the losses before and after
        before, after = (js("toPrecision(3)", report[f"{level}_loss_{when}"]) for when in ("before", "after"))
        assert f"{before} → {after}" in row, row
    assert "none" in row  # no dimension outside the training range
    assert page.execute_script("return window.__notReloaded") is True


def test_the_skill_strip_fills_while_a_client_acts(page, server) -> None:
    key = server.client.register("arm-strip", "tiny")["reply_key"]
    server.client.adapt("arm-strip", [tiny_demo(2)])
    session = open_session([server.zenoh_endpoint])
    try:
        client = ActClient(session, "arm-strip", reply_key=key, timeout=0.5)
        rng = np.random.default_rng(0)
        fresh = sum(client.act(rng.uniform(-1, 1, 3).astype(np.float32)).fresh for _ in range(150))
        assert fresh >= 120, fresh  # a busy machine may miss a few deadlines; the server still counts what it answers
        strip = 'article[data-robot="arm-strip"] canvas.strip'
        until(lambda: int(q(page, strip)[0].get_attribute("data-count")) >= fresh, what="the acts in the strip")
        painted = page.execute_script(
            "const c = arguments[0], d = c.getContext('2d').getImageData(c.width - 4, 10, 1, 1).data;"
            "return [d[0], d[1], d[2]];",
            q(page, strip)[0],
        )
        assert painted != [243, 243, 243], "the newest act is not painted"  # the empty strip's colour
        count = int(q(page, strip)[0].get_attribute("data-count"))
        assert fresh <= count <= 150 and card_text(page, "arm-strip", ".caption").startswith(f"last {count} acts")
        figures = card_text(page, "arm-strip", "dl.figures")
        assert " Hz" in figures and "µs" in figures and "none yet" not in figures, figures
        rate = float(card_text(page, "arm-strip", ".figure:nth-child(1) dd").split()[0])
        assert rate > 5, rate
        # stopped, the robot is served its hold action: skill -1, a grey band, the caption says so
        server.client.stop("arm-strip")
        assert any(client.act(np.zeros(3, np.float32)).stopped for _ in range(20))
        until(lambda: "holding (stopped)" in card_text(page, "arm-strip", ".caption"), what="the hold in the strip")
    finally:
        session.close()


def test_errors_are_counted_per_robot_with_when_and_why(page, server) -> None:
    server.client.register("arm-err", "tiny")
    session = open_session([server.zenoh_endpoint])
    try:
        wrong = np.zeros(5, "<f4").tobytes()  # the model takes 3 values
        until(lambda: bool(list(session.get("dmil/@v1/robots/arm-err/act", payload=wrong, timeout=2.0))))
    finally:
        session.close()
    until(lambda: q(page, 'article[data-robot="arm-err"] tr[data-code="bad_size"]'), what="the bad_size row")
    row = card_text(page, "arm-err", 'tr[data-code="bad_size"]')
    assert "act" in row and "3 little-endian float32" in row and ("ago" in row or "just now" in row), row


# ---------------------------------------------------------------------------------------------------- what it does


def test_stop_resume_and_rollback_work_from_the_buttons_with_the_token_and_are_refused_without(page, server) -> None:
    c = server.client
    c.register("arm-act", "tiny")
    c.adapt("arm-act", [tiny_demo(3)])
    c.adapt("arm-act", [tiny_demo(4)])
    until(lambda: q(page, 'article[data-robot="arm-act"] tr[data-version="2"].current'), what="v2 serving")
    message = 'article[data-robot="arm-act"] .message'

    click(page, "arm-act", "button.stop")
    until(lambda: "refused" in q(page, message)[0].text, what="the refusal")
    refused = q(page, message)[0].text
    assert "401 unauthorized" in refused and "no token entered in this tab" in refused, refused
    click(page, "arm-act", 'button.rollback[data-version="1"]')
    until(lambda: "rollback to v1 refused: 401" in q(page, message)[0].text, what="the rollback's refusal")
    assert c.robot("arm-act")["state"] == "serving" and c.robot("arm-act")["version"] == 2

    enter_token(page, "not-the-token")
    click(page, "arm-act", "button.stop")
    until(lambda: "wrong bearer token" in q(page, message)[0].text, what="a wrong token's refusal")
    q(page, "#token-forget")[0].click()

    enter_token(page)
    assert TOKEN not in page.current_url
    click(page, "arm-act", "button.stop")
    until(lambda: c.robot("arm-act")["state"] == "stopped", what="the stop")
    until(lambda: card_text(page, "arm-act", ".state") == "stopped", what="the stopped state on the page")
    click(page, "arm-act", "button.resume")
    until(lambda: c.robot("arm-act")["state"] == "serving", what="the resume")
    click(page, "arm-act", 'button.rollback[data-version="1"]')
    until(lambda: c.robot("arm-act")["version"] == 1, what="the rollback")
    until(lambda: q(page, 'article[data-robot="arm-act"] tr[data-version="1"].current'), what="v1 current")
    assert "rollback to v1: done (state serving, version 1)" in q(page, message)[0].text


def test_recording_from_its_button_lists_the_episodes_and_downloads_them_with_the_token(page, server) -> None:
    key = server.client.register("arm-rec", "tiny")["reply_key"]
    enter_token(page)
    until(lambda: card_text(page, "arm-rec", ".record-state") == "not recording", what="the recording box")
    click(page, "arm-rec", "button.record")
    until(lambda: card_text(page, "arm-rec", ".record-state") == "recording", what="recording on")
    session = open_session([server.zenoh_endpoint])
    client = ActClient(session, "arm-rec", timeout=1.0, reply_key=key)
    for mark in (0, 1):  # two episodes: the client's mark closes the first, the stop the second
        client.episode = mark
        for _ in range(10):
            client.act(np.zeros(3))
    client.close()
    session.close()
    server.client.stop("arm-rec")
    until(lambda: len(q(page, 'article[data-robot="arm-rec"] li[data-episode]')) == 2, what="two episodes listed")
    click(page, "arm-rec", "button.episode-lerobot")
    until(lambda: "downloaded arm-rec-" in card_text(page, "arm-rec", ".message"), what="the download")
    assert card_text(page, "arm-rec", ".message").endswith(".tar")


def test_adapt_from_a_file_and_delete_from_the_page(page, server, tmp_path) -> None:
    c = server.client
    c.register("arm-file", "tiny")
    obs, act = tiny_demo(5, steps=40)
    demo = tmp_path / "demo.npz"
    demo.write_bytes(npz_bytes(observations=obs, actions=act))
    enter_token(page)
    until(lambda: q(page, 'article[data-robot="arm-file"]'), what="the robot's card")
    click(page, "arm-file", "button.adapt")  # fills the form's robot id
    assert q(page, "#adapt-robot")[0].get_attribute("value") == "arm-file"
    q(page, "#adapt-settings")[0].send_keys('{"steps": 5}')
    q(page, "#adapt-file")[0].send_keys(str(demo))
    q(page, "#adapt-go")[0].click()
    until(lambda: "now serving v1" in q(page, "#adapt-result")[0].text, timeout=60, what="the adaptation")
    assert "1 demonstration(s) of 40 steps" in q(page, "#adapt-result")[0].text
    history = c.robot("arm-file")["history"]
    assert [h["version"] for h in history] == [1] and history[0]["report"]["steps"] == 5
    until(lambda: q(page, 'article[data-robot="arm-file"] tr[data-version="1"].current'), what="v1 on the page")

    q(page, "#adapt-settings")[0].clear()
    q(page, "#adapt-settings")[0].send_keys('{"steps": -1}')  # refused by the server, which says why
    q(page, "#adapt-go")[0].click()
    until(lambda: "adapt refused: 422 bad_settings" in q(page, "#adapt-result")[0].text, what="the refusal")

    click(page, "arm-file", "button.delete")
    click(page, "arm-file", "button.confirm-delete")
    until(lambda: not q(page, 'article[data-robot="arm-file"]'), what="the card to go")
    assert "deleted robot arm-file" in q(page, "#notice")[0].text
    assert "arm-file" not in [r["robot_id"] for r in c.robots()]


# ---------------------------------------------------------------------------------------------------- security


def test_the_page_forbids_inline_and_remote_script_and_framing(server) -> None:
    with urllib.request.urlopen(server.url + "/", timeout=10) as r:
        html, headers = r.read().decode(), r.headers
    csp = headers["Content-Security-Policy"]
    for rule in ("default-src 'self'", "script-src 'self'", "style-src 'self'", "frame-ancestors 'none'"):
        assert rule in csp, csp
    assert "unsafe" not in csp and "http" not in csp
    assert headers["X-Content-Type-Options"] == "nosniff" and headers["Content-Type"].startswith("text/html")
    assert "<script>" not in html and "style=" not in html and "http://" not in html and "https://" not in html
    for path, ctype in (("/ui/app.js", "text/javascript"), ("/ui/style.css", "text/css")):
        with urllib.request.urlopen(server.url + path, timeout=10) as r:
            assert r.headers["Content-Type"].startswith(ctype) and r.headers["X-Content-Type-Options"] == "nosniff"
            asset = r.read().decode()
        assert "http://" not in asset and "https://" not in asset and "innerHTML =" not in asset
    status, body = http(server, "/ui/live", token=None)  # --reads open: readable as GET /robots is
    assert status == 200 and "robots" in json.loads(body)
    assert json.loads(http(server, "/openapi.json")[1])["paths"]["/ui/live"]["get"]  # declared, fuzzed


def test_markup_from_the_server_is_shown_as_text(page, server) -> None:
    server.client.register("arm-markup", MARKUP)
    until(lambda: q(page, 'article[data-robot="arm-markup"]'), what="the robot's card")
    card = 'article[data-robot="arm-markup"]'
    assert MARKUP in card_text(page, "arm-markup", "dl.facts")
    assert MARKUP in q(page, "#adapt-model")[0].text  # the model list
    assert not q(page, f"{card} img, {card} script") and page.execute_script("return window.__xss") is None
    # the browser enforces the policy: an inline script put into the page does not run
    page.execute_script("const s = document.createElement('script'); s.textContent = 'window.__inline = 1';"
                        "document.body.append(s);")  # fmt: skip
    assert page.execute_script("return window.__inline") is None
    # crafted data where the server puts free text: a reason, a report's dimension names, an error's detail
    evil = {
        "server": {"server_id": "<b>s</b>", "reads": "open", "token_required": True, "now": 100.0,
                   "models": [{"name": MARKUP, "embodiment": "<i>e</i>", "num_skills": 2}]},
        "robots": [{
            "robot_id": "<img src=x onerror=window.__xss=3>", "model": MARKUP, "embodiment": "<svg onload=x>",
            "version": 1, "state": "failed", "stopped": False, "backend": "<u>numpy</u>", "num_skills": 2,
            "reason": "<script>window.__xss=4</script>",
            "history": [{"version": 1, "created": 99.0, "backend": "numpy", "report": {
                "demos": 1, "demo_steps": 10, "outside_training_range": ["<img src=y onerror=window.__xss=5>"],
                "levels": "<b>both</b>", "steps": 5, "lr": 0.1}}],
            "live": {"skills": [0, 1, -1], "versions": [[0, 1]], "dropped": 0, "now": 100.0, "errors": {
                "bad_request": {"count": 1, "last": 99.0, "where": "act",
                                "detail": "<img src=z onerror=window.__xss=6>"}}},
        }],
    }  # fmt: skip
    # rendered and read in one script, so that the page's next poll (real data) cannot come in between
    shown = page.execute_script(
        "window.dmilPage.render(arguments[0]);"
        "const card = document.querySelector('article.robot');"
        "return {id: card.dataset.robot, text: card.textContent, server: document.getElementById('server-facts')"
        ".textContent, elements: document.querySelectorAll('main img, main script, main svg, main b, main u, "
        "main i, header b').length, xss: window.__xss === undefined ? null : window.__xss};",
        evil,
    )
    robot = evil["robots"][0]
    assert shown["id"] == robot["robot_id"] and shown["elements"] == 0 and shown["xss"] is None, shown
    for free_text in (robot["robot_id"], robot["reason"], robot["embodiment"], robot["backend"], MARKUP,
                      robot["history"][0]["report"]["outside_training_range"][0], "<b>both</b>",
                      robot["live"]["errors"]["bad_request"]["detail"]):  # fmt: skip
        assert free_text in shown["text"], free_text
    assert "<b>s</b>" in shown["server"] and "<i>e</i>" in shown["server"]


def test_with_reads_robots_the_feed_and_so_the_page_need_the_token(browser, tiny_bundle, tmp_path) -> None:
    srv = ServerProcess([tiny_bundle], tmp_path / "s", extra=["--reads", "robots"]).wait_ready()
    try:
        srv.client.register("arm-guarded")
        status, body = http(srv, "/ui/live", token=None)
        assert status == 401 and "--reads robots" in json.loads(body)["detail"]
        assert http(srv, "/ui/live")[0] == 200 and http(srv, "/", token=None)[0] == 200  # the page's files: no data
        browser.get(srv.url + "/")
        browser.execute_script("sessionStorage.clear()")
        browser.get(srv.url + "/")
        until(lambda: q(browser, "#banner")[0].is_displayed(), what="the banner")
        assert "needs the operator token" in q(browser, "#banner")[0].text
        assert "--reads robots" in q(browser, "#banner")[0].text and not q(browser, "article.robot")
        enter_token(browser)
        until(lambda: q(browser, 'article[data-robot="arm-guarded"]'), what="the robot once the token is given")
        assert not q(browser, "#banner")[0].is_displayed() and TOKEN not in browser.current_url
        browser.refresh()  # the token stays for this tab (sessionStorage)
        until(lambda: q(browser, 'article[data-robot="arm-guarded"]'), what="the robot after a reload")
    finally:
        srv.stop()
    assert TOKEN not in srv.output()


def test_the_live_feed_keeps_bounded_figures_per_robot() -> None:
    """The act path keeps at most ACT_RING acts per robot and the strip shows the last STRIP of them."""
    from server.live import ACT_RING, STRIP, RobotLive

    live = RobotLive()
    start = time.perf_counter()
    for i in range(3 * ACT_RING):
        live.act(start + i * 1e-3, float(i % 100), i // 200 % 3, 1 + i // 2900)
    threads = [threading.Thread(target=lambda: [live.error("bad_size", "x" * 1000, "act") for _ in range(50)])
               for _ in range(4)]  # fmt: skip
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    figures = live.figures()
    assert len(live.acts) == ACT_RING and figures["acts_kept"] == ACT_RING and len(figures["skills"]) == STRIP
    assert figures["errors"]["bad_size"]["count"] == 200 and len(figures["errors"]["bad_size"]["detail"]) == 300
    assert figures["compute_us"]["p50"] == pytest.approx(np.percentile([i % 100 for i in range(2048, 3072)], 50))
    tail = [1 + i // 2900 for i in range(3 * ACT_RING)][-STRIP:]
    assert figures["versions"] == [[0, 1], [tail.index(2), 2]]
    assert figures["skills"][-1] == (3 * ACT_RING - 1) // 200 % 3
