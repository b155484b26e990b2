"""The web trajectory viewer of ``vlndist serve`` (``/viewer``): its JSON endpoints over HTTP, and the page
itself in a real headless Chromium driven by selenium (Debian's ``chromium`` and ``chromium-driver``;
``scripts/install-browser.sh`` installs them, ``.ci/run`` does so and requires the browser test to run).
The browser test runs the served policy from the page, checks what the page draws against the server's own
answer, replays a results file, and saves a screenshot (``VLNDIST_VIEWER_SCREENSHOT``: where to; the
picture in docs/SERVING.md is one)."""

from __future__ import annotations

import json
import os
import re
import shutil
import time
from argparse import Namespace
from pathlib import Path

import pytest
from conftest import Server

TOKEN = "viewer-token"


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A briefly trained run of the packaged smoke config (the synthetic world), stopped by its update count."""
    from learner.config import load_config
    from learner.local import train

    out = tmp_path_factory.mktemp("viewer") / "run"
    train(load_config("smoke", ["phases=[{algo: bc, updates: 12}]", "eval_every=12"]), out, quiet=True)
    return out


@pytest.fixture(scope="module")
def server(run):
    from vlndist.serve.cli import build_local_app

    mp = pytest.MonkeyPatch()
    mp.setenv("VLNDIST_API_TOKEN", TOKEN)
    args = Namespace(checkpoint=str(run), model_uri=None, data=None, max_body_bytes=1 << 20, max_batch_size=32,
                     batch_wait_ms=2.0, torch_threads=None)
    s = Server(build_local_app(args), token=TOKEN)
    yield s
    s.stop()
    mp.undo()


def get(server, path: str, token=TOKEN, **params):
    from urllib.parse import urlencode

    return server.call("GET", path + ("?" + urlencode(params) if params else ""), token=token)


def test_viewer_data_endpoints(server):
    scans = get(server, "/v1/scans").json()
    assert scans["scans"] and "val_seen" in scans["splits"]
    first = scans["scans"][0]
    g = get(server, "/v1/graph", scan=first["scan"]).json()
    n = len(g["viewpoints"])
    assert n == first["viewpoints"] and len(g["positions"]) == n == len(g["floors"]) == len(g["included"])
    assert g["edges"] and all(0 <= i < n and 0 <= j < n and i != j for i, j in g["edges"])
    assert len({tuple(sorted(e)) for e in g["edges"]}) == len(g["edges"])  # each undirected edge once
    page = get(server, "/v1/episodes", split="val_seen", limit=5).json()
    assert page["total"] >= len(page["episodes"]) == 5
    ep = page["episodes"][0]
    assert ep["gold"][0] == ep["start"] and ep["instruction"]
    nxt = get(server, "/v1/episodes", split="val_seen", offset=5, limit=5).json()["episodes"]
    assert nxt[0]["instr_id"] != ep["instr_id"]


@pytest.mark.parametrize("space", ["tree", "panoramic"])
def test_each_decision_names_the_tree_node_it_leads_to(server, space):
    """What the viewer draws from: after each decision, the agent's node in the answer's tree, which holds the
    viewpoint the decision walked to (in the panoramic space a move back reuses a node)."""
    eps = get(server, "/v1/episodes", split="val_seen", limit=12).json()["episodes"]
    for ep in eps:
        ans = server.call("POST", "/v1/navigate", {"scan": ep["scan"], "viewpoint": ep["start"], "heading": ep["heading"],
                                                   "instruction": ep["instruction"], "action_space": space}).json()
        tree, here = ans["tree"], 0
        for d in ans["decisions"]:
            assert 0 <= d["node"] < len(tree)
            if d["stop"]:
                assert d["node"] == here
            else:
                assert tree[d["node"]]["viewpoint"] == d["walk"][-1]
            here = d["node"]
        assert tree[here]["viewpoint"] == ans["stop_viewpoint"]


def test_viewer_refusals_name_the_field(server):
    r = get(server, "/v1/graph", scan="nowhere")
    assert r.status_code == 422 and r.json()["error"]["field"] == "scan"
    r = get(server, "/v1/episodes", split="nope")
    assert r.status_code == 422 and "unknown split" in r.json()["error"]["message"]
    r = get(server, "/v1/episodes", split="val_seen", limit=10**6)
    assert r.status_code == 422 and r.json()["error"]["field"].endswith("limit")
    assert get(server, "/viewer/assets/..%2Fapp.py").status_code == 404
    assert get(server, "/viewer/assets/nothing.js").status_code == 404


def test_viewer_page_is_offline_and_public(server):
    import requests

    page = requests.get(server.url + "/viewer", timeout=10)  # no token: the page holds no data
    assert page.status_code == 200 and "text/html" in page.headers["content-type"]
    refs = re.findall(r'(?:src|href)="([^"]+)"', page.text)
    assert refs and not [r for r in refs if re.match(r"(https?:)?//", r)]
    for ref in refs:
        asset = requests.get(f"{server.url}/{ref}", timeout=10)
        assert asset.status_code == 200 and len(asset.content) > 500, ref
    assert requests.get(server.url + "/v1/scans", timeout=10).status_code == 401  # the data needs the token
    metrics = get(server, "/metrics").text
    assert 'endpoint="/viewer/assets"' in metrics and 'endpoint="/v1/graph"' in metrics


# --- the page in a real browser ----------------------------------------------------------------------------
def chrome():
    """A headless Chromium under selenium; skipped (failed where VLNDIST_REQUIRE_BROWSER=1) when absent."""
    binary, driver = shutil.which("chromium") or shutil.which("chromium-browser"), shutil.which("chromedriver")
    try:
        from selenium import webdriver
    except ImportError:
        webdriver = None
    if webdriver is None or not binary or not driver:
        why = ("no headless browser: install Debian's chromium and chromium-driver (scripts/install-browser.sh) "
               "and selenium (pip install -e '.[dev]')")
        if os.environ.get("VLNDIST_REQUIRE_BROWSER") == "1":
            pytest.fail(why)
        pytest.skip(why)
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = binary
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--disable-quic",
                 "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--window-size=1400,900"):
        opts.add_argument(flag)
    return webdriver.Chrome(service=Service(driver), options=opts)


def wait_for(fn, what: str, timeout: float = 30.0):
    deadline = time.time() + timeout
    while time.time() < deadline:
        value = fn()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"the viewer page did not {what} within {timeout:.0f} s")


def test_viewer_in_a_browser(server, tmp_path):
    from selenium.webdriver.common.by import By

    browser = chrome()
    try:
        browser.set_page_load_timeout(30)
        browser.get(server.url + "/viewer")
        svg = browser.find_element(By.ID, "map")
        wait_for(lambda: "required" in browser.find_element(By.ID, "status").text, "ask for the token")
        token = browser.find_element(By.ID, "token")
        token.send_keys(TOKEN)
        browser.execute_script("arguments[0].dispatchEvent(new Event('change'))", token)
        wait_for(lambda: browser.execute_script("return document.body.dataset.ready"), "load the scans and splits")
        assert int(browser.execute_script("return document.querySelectorAll('#map .node').length")) > 10

        # an episode of val_seen, run by the served policy from the page
        episodes = get(server, "/v1/episodes", split="val_seen", limit=50).json()["episodes"]
        ep = episodes[3]
        browser.execute_script("const s = document.getElementById('episode'); s.value = arguments[0];"
                               "s.dispatchEvent(new Event('change'))", ep["instr_id"])
        wait_for(lambda: browser.find_element(By.ID, "start").get_attribute("value") == ep["start"], "pick the episode")
        browser.find_element(By.ID, "run").click()
        wait_for(lambda: svg.get_attribute("data-moves") not in (None, "0")
                 and svg.get_attribute("data-step") == svg.get_attribute("data-moves"), "play the episode", 60)

        served = server.call("POST", "/v1/navigate", {"scan": ep["scan"], "viewpoint": ep["start"],
                                                      "heading": ep["heading"], "instruction": ep["instruction"]}).json()
        moves = [d for d in served["decisions"] if not d["stop"]]
        assert int(svg.get_attribute("data-moves")) == served["steps"]
        assert int(svg.get_attribute("data-numbered")) == len(moves)
        assert svg.get_attribute("data-here") == served["stop_viewpoint"]
        # the server's trajectory tree drawn: one arrow per node but the root; the pursuing ones from the root
        # to the agent's node after the last decision, the others deprecated
        assert int(svg.get_attribute("data-pursuing")) == served["tree"][served["decisions"][-1]["node"]]["depth"]
        assert int(svg.get_attribute("data-pursuing")) + int(svg.get_attribute("data-deprecated")) == len(served["tree"]) - 1
        counts = browser.execute_script(
            "return ['.gold', '.goal', '.pursue', '.deprecated', '.move', '.start', '.here']"
            ".map(s => document.querySelectorAll('#overlay ' + s).length)")
        assert counts[0] == 1 and counts[1] == 1 and counts[4] == len(moves) and counts[5] == 1 and counts[6] == 1
        gold_points = browser.execute_script("return document.querySelector('#overlay .gold').getAttribute('points')")
        assert len(gold_points.split()) == len(ep["gold"])
        assert len(browser.find_elements(By.CSS_SELECTOR, "#moves li")) == served["steps"]

        shot = Path(os.environ.get("VLNDIST_VIEWER_SCREENSHOT") or tmp_path / "viewer.png")
        browser.save_screenshot(str(shot))
        assert shot.stat().st_size > 20_000

        # step back: the tree shrinks to its first move
        browser.find_element(By.ID, "first").click()
        browser.find_element(By.ID, "next").click()
        assert svg.get_attribute("data-step") == "1"
        assert int(svg.get_attribute("data-numbered")) == (0 if served["decisions"][0]["stop"] else 1)

        # a results file of that episode, replayed hop by hop
        results = tmp_path / "results.json"
        results.write_text(json.dumps([{"instr_id": ep["instr_id"],
                                        "trajectory": [[v, 0.0, 0.0] for v in served["trajectory"]]}]))
        browser.find_element(By.ID, "results").send_keys(str(results))
        hops = sum(a != b for a, b in zip(served["trajectory"], served["trajectory"][1:]))
        wait_for(lambda: svg.get_attribute("data-moves") == str(hops + 1)
                 and svg.get_attribute("data-step") == svg.get_attribute("data-moves"), "replay the results file", 60)
        assert svg.get_attribute("data-here") == served["trajectory"][-1]
        assert int(svg.get_attribute("data-numbered")) == hops
        assert "error" not in browser.find_element(By.ID, "status").get_attribute("class")
    finally:
        browser.quit()

