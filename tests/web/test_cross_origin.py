"""A web page from elsewhere changes nothing (issue 16), in a real headless Chromium.

The attacker's site is a second loopback HTTP server on another port (another origin). Its page
tries what any page the engineer's browser opens could try against 127.0.0.1: a bodiless
cross-site POST (e-stop), an auto-submitted form (reset), a JSON PATCH (needs a CORS preflight),
and a websocket to the live view (whose controls change the configuration). DNS rebinding is
the attacker's own name resolved to 127.0.0.1 (Chromium's --host-resolver-rules), so the page
is same-origin with the name it was loaded from: the server must refuse the foreign Host.
The server runs the demo's rule (simulated bike, loopback, no token): Host and Origin alone
must stop all of it, while the dashboard itself and scripts keep working.
"""

from __future__ import annotations

import http.server
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.server.processes import wait_for
from server.live_server import LiveServer, launch_chromium
from server.process_sessions import free_port

ATTACK = """<!doctype html><html><body>
<form id="f" method="POST" action="http://127.0.0.1:{port}/api/reset" target="sink"></form>
<iframe name="sink"></iframe>
<script>
window.results = {{}};
async function attack() {{
  const api = "http://127.0.0.1:{port}";
  try {{ await fetch(api + "/api/estop", {{method: "POST", mode: "no-cors"}}); window.results.estop = "sent"; }}
  catch (e) {{ window.results.estop = "blocked"; }}
  try {{
    const r = await fetch(api + "/api/config", {{method: "PATCH", headers: {{"content-type": "application/json"}},
                                                body: JSON.stringify({{assist_mode: "dob", omega_c_hz: 25, force: true}})}});
    window.results.patch = "answered " + r.status;
  }} catch (e) {{ window.results.patch = "blocked"; }}
  document.getElementById("f").submit();
  window.results.form = "submitted";
  window.results.ws = await new Promise((resolve) => {{
    const ws = new WebSocket("ws://127.0.0.1:{view_port}", ["viser-v{viser_version}"]);
    ws.onopen = () => resolve("open");
    ws.onerror = () => resolve("refused");
    setTimeout(() => resolve("timeout"), 5000);
  }});
  window.results.done = true;
}}
attack();
</script></body></html>"""


class _Site(http.server.ThreadingHTTPServer):
    """The attacker's site: one page, on its own loopback port."""


@pytest.fixture(scope="module")
def open_server() -> Iterator[LiveServer]:
    server = LiveServer(token=None).start()
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="module")
def attacker_site(open_server: LiveServer) -> Iterator[str]:
    import viser

    page = ATTACK.format(port=open_server.port, view_port=open_server.view_port, viser_version=viser.__version__).encode()

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            self.send_response(200)
            self.send_header("content-type", "text/html")
            self.end_headers()
            self.wfile.write(page)

        def log_message(self, *args: Any) -> None:
            pass

    site = _Site(("127.0.0.1", free_port()), Handler)
    thread = threading.Thread(target=site.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{site.server_address[1]}/attack.html"
    finally:
        site.shutdown()
        site.server_close()


@pytest.fixture(scope="module")
def rebinding_browser(playwright_session: Any) -> Iterator[Any]:
    """Chromium resolving the attacker's name evil.example to 127.0.0.1 (what a rebinding DNS does)."""
    b = launch_chromium(playwright_session, "--host-resolver-rules=MAP evil.example 127.0.0.1")
    try:
        yield b
    finally:
        b.close()


def test_a_page_from_another_origin_changes_nothing(page: Any, open_server: LiveServer, attacker_site: str,
                                                    screenshots: Path) -> None:
    http_ = open_server.http
    http_.post("/api/reset")
    before = http_.get("/api/config").json()
    http_.post("/api/estop")  # the operator's e-stop: the attack must not clear it with its form post
    page.goto(attacker_site)
    page.wait_for_function("window.results && window.results.done === true", timeout=20_000)
    page.wait_for_timeout(500)  # the form post's navigation lands
    results = page.evaluate("window.results")
    assert results["ws"] == "refused", results  # the view's websocket: no session, so no controls to drive
    assert results["patch"] == "blocked", results  # no CORS for foreign origins: the preflight fails
    status = http_.get("/api/status").json()
    assert status["safety"]["safe_state"] is True and status["safety"]["cause"] == "estop"  # still latched
    assert http_.get("/api/config").json() == before
    writes = [e for e in status["events"] if e["kind"] == "write"]
    assert all("evil" not in e["detail"] and str(attacker_site.split("/")[2]) not in e["detail"] for e in writes)
    assert http_.post("/api/reset").json()["safe_state"] is False  # a script (no Origin) still may
    page.screenshot(path=str(screenshots / "cross_origin_attack.png"))


def test_dns_rebinding_is_refused_by_the_host_check(rebinding_browser: Any, open_server: LiveServer) -> None:
    context = rebinding_browser.new_context()
    try:
        tab = context.new_page()
        for url in (f"http://evil.example:{open_server.port}/api/config", f"http://evil.example:{open_server.port}/",
                    f"http://evil.example:{open_server.view_port}/"):
            response = tab.goto(url)
            assert response is not None and response.status == 403, url
            assert "not this server" in tab.content()
        # the same browser, at the server's own name: the dashboard works
        response = tab.goto(f"http://localhost:{open_server.port}/")
        assert response is not None and response.status == 200
    finally:
        context.close()


def test_the_dashboard_writes_without_a_token_on_the_open_demo(page: Any, open_server: LiveServer) -> None:
    """Same-origin writes of the dashboard itself keep working (no token needed on the loopback demo)."""
    open_server.http.post("/api/reset")
    page.goto(open_server.url + "/")
    page.wait_for_function("document.getElementById('s-t_s').textContent !== '—'", timeout=15_000)
    page.wait_for_function("document.getElementById('status-line').textContent.includes('backend')", timeout=15_000)
    page.click("#estop")
    # the button's own result (the page's other text has "SAFE" too: the tuning panel's verdict)
    page.wait_for_function("document.getElementById('apply-result').textContent.startsWith('E-stop')", timeout=10_000)
    status = open_server.http.get("/api/status").json()
    assert status["safety"]["safe_state"] is True
    # the dashboard's page may call the e-stop port (its CORS admits the server's own origin only)
    assert status["safety"]["detail"] == "e-stop port: dashboard e-stop"
    page.click("#reset")
    page.wait_for_function("document.getElementById('s-safe').textContent === 'assisting'", timeout=10_000)
    audit = [e for e in open_server.http.get("/api/status").json()["events"] if e["kind"] == "write"]
    assert audit[-1]["cause"] == "POST /api/reset" and f"127.0.0.1:{open_server.port}" in audit[-1]["detail"]


def test_a_page_from_another_origin_cannot_use_the_estop_port(page: Any, open_server: LiveServer, attacker_site: str) -> None:
    """The e-stop port keeps the REST app's rule: a foreign page's bodiless POST reaches it (a
    browser sends that without asking) and is refused by its Origin; a JSON POST is stopped by
    the browser at the preflight, which the port refuses for that origin."""
    http_ = open_server.http
    port = http_.get("/api/status").json()["loop"]["estop_port"]["port"]
    http_.post("/api/reset")
    page.goto(attacker_site)
    page.wait_for_function("window.results && window.results.done === true", timeout=20_000)
    results = page.evaluate("""async (port) => {
        const url = "http://127.0.0.1:" + port + "/api/estop";
        const out = {};
        try { await fetch(url, {method: "POST", mode: "no-cors", body: "{}"}); out.simple = "sent"; }
        catch (e) { out.simple = "blocked"; }
        try {
          const r = await fetch(url, {method: "POST", headers: {"content-type": "application/json"}, body: "{}"});
          out.json = "answered " + r.status;
        } catch (e) { out.json = "blocked"; }
        return out;
    }""", port)
    assert results == {"simple": "sent", "json": "blocked"}, results
    status = http_.get("/api/status").json()
    assert status["safety"]["safe_state"] is False, status["safety"]  # neither e-stop took effect


def test_the_dashboard_estop_falls_back_to_rest_when_the_port_fails(page: Any, open_server: LiveServer) -> None:
    """The e-stop port unreachable (its requests aborted in the browser): the same button's
    e-stop goes through POST /api/estop, which the audit shows."""
    port = open_server.http.get("/api/status").json()["loop"]["estop_port"]["port"]
    open_server.http.post("/api/reset")
    page.route(f"http://127.0.0.1:{port}/**", lambda route: route.abort())
    page.goto(open_server.url + "/")
    page.wait_for_function("document.getElementById('status-line').textContent.includes('backend')", timeout=15_000)
    page.click("#estop")
    # the button's own result (the page's other text has "SAFE" too: the tuning panel's verdict)
    page.wait_for_function("document.getElementById('apply-result').textContent.startsWith('E-stop')", timeout=10_000)
    status = open_server.http.get("/api/status").json()
    assert status["safety"]["safe_state"] is True and status["safety"]["detail"] == "dashboard e-stop"

    def last_write() -> str:  # the audit event follows the answer the page already has
        audit = [e for e in open_server.http.get("/api/status").json()["events"] if e["kind"] == "write"]
        return str(audit[-1]["cause"])

    wait_for(lambda: last_write() == "POST /api/estop", 5.0, "the REST e-stop's audit event")
    assert open_server.http.post("/api/reset").json()["safe_state"] is False
