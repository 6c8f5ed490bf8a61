"""Every committed report page (reports/**/index.html) opened in a real browser: headless Chromium, driven over
the DevTools protocol.

A page fails on an image that does not load, an in-page link (``href="#x"``) with no element of id ``x``, a link
to a file beside the report that is not there, a console error or an uncaught exception. A screenshot of each
page's first screen (1280 x 900) is saved in a folder the test prints (``TMD_BAYES_SCREENSHOTS`` chooses it).

Chromium is Debian's package (``apt-get install chromium``, which ``.ci/run`` installs); without it, or without
the ``websocket-client`` package (the test extra), the test is skipped with the reason. Slow: it starts a browser.
"""

import base64
import json
import os
import shutil
import subprocess
import tempfile
import time
import urllib.parse
import urllib.request
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parent.parent
PAGES = sorted((REPO / "reports").glob("**/index.html"))
WIDTH, HEIGHT = 1280, 900
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--disable-extensions", "--disable-default-apps", "--mute-audio", "--hide-scrollbars",
                  f"--window-size={WIDTH},{HEIGHT}", "--remote-debugging-port=0", "--remote-allow-origins=*"]

#: JavaScript run in the page once it has loaded: every image loaded eagerly again (lazy ones included), every
#: in-page anchor resolved, every relative link listed
CHECK_JS = r"""
(async () => {
  const imgs = Array.from(document.images);
  const broken = [];
  await Promise.all(imgs.map(img => new Promise(resolve => {
    const probe = new Image();
    probe.onload = () => { if (probe.naturalWidth === 0) broken.push(img.getAttribute('src')); resolve(); };
    probe.onerror = () => { broken.push(img.getAttribute('src')); resolve(); };
    probe.src = img.src;
  })));
  const missing = [];
  for (const a of document.querySelectorAll('a[href^="#"]')) {
    const id = decodeURIComponent(a.getAttribute('href').slice(1));
    if (id && !document.getElementById(id) && document.getElementsByName(id).length === 0) missing.push(id);
  }
  const links = Array.from(document.querySelectorAll('a[href]')).map(a => a.getAttribute('href'))
    .filter(h => !h.startsWith('#') && !/^[a-z]+:/i.test(h));
  return JSON.stringify({images: imgs.length, broken, missing, links, title: document.title,
                         height: document.documentElement.scrollHeight});
})()
"""


def _chromium():
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


class DevTools:
    """One page's DevTools connection: commands answered in order, events collected."""

    def __init__(self, ws_url):
        import websocket

        self.ws = websocket.create_connection(ws_url, timeout=60, suppress_origin=True)
        self.next_id = 0
        self.events = []

    def call(self, method, **params):
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == self.next_id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            if "method" in msg:
                self.events.append(msg)

    def wait_for(self, event, timeout=60):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for i, e in enumerate(self.events):
                if e["method"] == event:
                    del self.events[i]
                    return e
            msg = json.loads(self.ws.recv())
            if "method" in msg:
                self.events.append(msg)
        raise TimeoutError(event)

    def close(self):
        self.ws.close()


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    exe = _chromium()
    if exe is None:
        pytest.skip("no Chromium here (Debian: apt-get install chromium; .ci/run installs it)")
    pytest.importorskip("websocket", reason="websocket-client is not installed (pip install -e '.[test]')")
    profile = tempfile.mkdtemp(prefix="tmd-bayes-chromium-")
    proc = subprocess.Popen([exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "about:blank"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        port_file = Path(profile) / "DevToolsActivePort"
        deadline = time.monotonic() + 60
        while not (port_file.is_file() and port_file.read_text().strip()):
            if proc.poll() is not None:
                pytest.fail(f"chromium exited with status {proc.returncode}: {proc.stderr.read()[-2000:]}")
            if time.monotonic() > deadline:
                pytest.fail("chromium did not open its DevTools port within 60 s")
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=30) as r:
            targets = json.load(r)
        page = next(t for t in targets if t.get("type") == "page")
        tools = DevTools(page["webSocketDebuggerUrl"])
        for domain in ("Page", "Runtime", "Log", "Network"):
            tools.call(f"{domain}.enable")
        tools.call("Emulation.setDeviceMetricsOverride", width=WIDTH, height=HEIGHT, deviceScaleFactor=1, mobile=False)
        out = os.environ.get("TMD_BAYES_SCREENSHOTS")
        shots = Path(out) if out else tmp_path_factory.mktemp("report-screenshots")
        shots.mkdir(parents=True, exist_ok=True)
        print(f"\nreport screenshots: {shots}")
        yield tools, shots
        tools.close()
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        shutil.rmtree(profile, ignore_errors=True)


def test_the_reports_are_committed():
    assert {p.parent.name for p in PAGES} >= {"paper", "fema", "heights", "priors"}


def inspect(tools, page: Path, shot: Path | None):
    """Open ``page`` and return (what the page check found, the problems), saving its first screen as ``shot``."""
    tools.events.clear()
    tools.call("Page.navigate", url=page.as_uri())
    tools.wait_for("Page.loadEventFired")
    res = tools.call("Runtime.evaluate", expression=CHECK_JS, awaitPromise=True, returnByValue=True)
    if "exceptionDetails" in res:
        pytest.fail(f"the page check itself failed: {res['exceptionDetails']}")
    info = json.loads(res["result"]["value"])
    if shot is not None:
        data = tools.call("Page.captureScreenshot", format="png",
                          clip={"x": 0, "y": 0, "width": WIDTH, "height": HEIGHT, "scale": 1})
        shot.write_bytes(base64.b64decode(data["data"]))
    problems = []
    if info["broken"]:
        problems.append(f"images that do not load: {info['broken']}")
    if info["missing"]:
        problems.append(f"in-page links to ids that do not exist: {info['missing']}")
    missing_files = [h for h in info["links"]
                     if (t := urllib.parse.unquote(h.split("#")[0].split("?")[0])) and not (page.parent / t).exists()]
    if missing_files:
        problems.append(f"links to files that are not beside it: {missing_files}")
    for e in tools.events:
        m, p = e["method"], e.get("params", {})
        if m == "Runtime.exceptionThrown":
            problems.append(f"uncaught exception: {p['exceptionDetails'].get('text')}")
        elif m == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
            problems.append("console error: " + " ".join(str(a.get("value", a.get("description", "")))
                                                         for a in p["args"]))
        elif m == "Log.entryAdded" and p["entry"].get("level") == "error":
            problems.append(f"console error: {p['entry'].get('text')} ({p['entry'].get('url', '')})")
        elif m == "Network.loadingFailed" and not p.get("canceled"):
            problems.append(f"failed to load: {p.get('errorText')}")
    return info, problems


@pytest.mark.parametrize("page", PAGES, ids=[str(p.parent.relative_to(REPO)) for p in PAGES])
def test_report_page_in_chromium(page, browser):
    tools, shots = browser
    shot = shots / ("_".join(page.parent.relative_to(REPO / "reports").parts) + ".png")
    info, problems = inspect(tools, page, shot)
    rel = page.relative_to(REPO)
    print(f"{rel}: {info['images']} images, {info['height']} px tall; screenshot {shot}")
    assert info["images"] > 0, f"{rel}: no image at all"
    assert not problems, f"{rel}: " + "; ".join(problems)


def test_the_check_finds_what_is_broken(browser, tmp_path):
    """A page with one fault of each kind: every one is reported (and a sound page beside it passes)."""
    tools, _ = browser
    good = tmp_path / "good.png"
    good.write_bytes(base64.b64decode(
        "iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAYAAAAfFcSJAAAADUlEQVR42mP8z8BQDwAEhQGAhKmMIQAAAABJRU5ErkJggg=="))
    ok = tmp_path / "ok.html"
    ok.write_text('<html><body><h2 id="a">A</h2><a href="#a">a</a><a href="good.png">png</a>'
                  '<img src="good.png"></body></html>', encoding="utf-8")
    info, problems = inspect(tools, ok, None)
    assert info["images"] == 1 and problems == []
    bad = tmp_path / "bad.html"
    bad.write_text('<html><body><h2 id="a">A</h2><a href="#nowhere">x</a><a href="gone.csv">csv</a>'
                   '<img src="missing.png"><script>console.error("boom")</script></body></html>', encoding="utf-8")
    _, problems = inspect(tools, bad, None)
    text = "; ".join(problems)
    assert "images that do not load: ['missing.png']" in text
    assert "in-page links to ids that do not exist: ['nowhere']" in text
    assert "links to files that are not beside it: ['gone.csv']" in text
    assert "console error: boom" in text
