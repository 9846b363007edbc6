"""The dashboard in a real headless Chromium (Debian's, driven by Playwright) against a real
`sanex serve`: submit through the form and watch it finish live, its evaluation's progress and
then the report's link, open the report, a figure, a comparison that loads again until its
report is there, and the Rerun viewer; see the service's 422 beside the field it names, a hostile
name shown as text everywhere; and on every page no console error and no request to another
origin."""

from __future__ import annotations

import base64
import re
from urllib.parse import urlsplit

import numpy as np
import pytest
from playwright.sync_api import expect, sync_playwright
from rerun.chunk import RrdReader

from engine.config import N_JOINTS, ExperimentConfig
from engine.records import EE, A
from service.artifacts.plots import FIGURE_NAMES
from service.artifacts.recording import APP_RUN
from tests.helpers import rrd
from tests.helpers.browser import CHROMIUM, CHROMIUM_FLAGS
from tests.helpers.server import served_pairs, wait_for

pytestmark = pytest.mark.browser
SLOW_SECONDS = 300  # the longest a step may take here: a run, a report computing, the viewer compiling
SLOW_PAGE_MS = SLOW_SECONDS * 1000
HOSTILE = "<script>alert(1)</script>"


@pytest.fixture(scope="module")
def server(serve):
    return serve(workers=2)


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    with sync_playwright() as playwright:
        context = playwright.chromium.launch_persistent_context(
            str(tmp_path_factory.mktemp("chromium-profile")),
            executable_path=CHROMIUM,
            headless=True,
            args=CHROMIUM_FLAGS,
        )
        context.set_default_timeout(SLOW_PAGE_MS)
        expect.set_options(timeout=SLOW_PAGE_MS)
        yield context
        context.close()


class Watched:
    """A page with what it logged: console errors, uncaught errors, dialogs and every request."""

    def __init__(self, context, origin: str) -> None:
        self.page = context.new_page()
        self.origin = origin
        self.allowed = {origin}
        self.expected: tuple[str, ...] = ()  # console errors a test asks for (the browser logs every 4xx)
        self.errors: list[str] = []
        self.dialogs: list[str] = []
        self.requests: list[str] = []
        self.page.on("console", lambda m: self.errors.append(m.text) if m.type == "error" else None)
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))
        self.page.on("dialog", lambda d: (self.dialogs.append(d.message), d.dismiss()))
        self.page.on("request", lambda r: self.requests.append(r.url))

    def elsewhere(self) -> list[str]:
        """Requests to any origin but the allowed ones (blob: and data: URLs are the page's own)."""
        out = []
        for url in self.requests:
            parts = urlsplit(url.removeprefix("blob:"))
            if parts.scheme != "data" and f"{parts.scheme}://{parts.netloc}" not in self.allowed:
                out.append(url)
        return out

    def check(self) -> None:
        assert [e for e in self.errors if not e.startswith(self.expected)] == []
        assert self.dialogs == [] and self.elsewhere() == []
        self.page.close()


@pytest.fixture
def watched(browser, server):
    w = Watched(browser, server.url)
    yield w
    w.check()


def test_the_api_docs_work_offline(watched, server):
    page = watched.page
    page.goto(server.url + "/docs")
    expect(page.locator(".swagger-ui .title")).to_contain_text("sanex")
    page.goto(server.url + "/redoc")
    expect(page.locator("h1")).to_contain_text("sanex")
    expect(page.get_by_text("API docs by Redocly")).to_be_visible()


def test_the_form_shows_the_services_422_beside_the_field_it_names(watched, server):
    watched.expected = ("Failed to load resource: the server responded with a status of 422",)
    page = watched.page
    page.goto(server.url + "/ui/new")
    page.select_option("#preset", "demo")
    page.fill("#config-episodes", "0")
    page.fill("#seeds", "0, one")
    page.click("#submit")
    expect(page.locator('[data-field="config.episodes"] .field-error')).to_contain_text("greater than or equal to 1")
    expect(page.locator('[data-field="seeds"] .field-error')).to_contain_text("valid integer")
    expect(page.locator("#config-episodes")).to_have_attribute("aria-invalid", "true")
    expect(page.locator('[data-field="name"] .field-error')).to_be_empty()
    assert page.url.endswith("/ui/new")  # nothing submitted: the form stays


# What the experiment page's evaluation line showed, each time it changed: its text, and whether
# the report's links were hidden then.
RECORD_EVALUATION = """
document.addEventListener("DOMContentLoaded", () => {
  const text = document.getElementById("evaluation-progress-text");
  if (!text) return;
  window.evaluationShown = [];
  const links = document.getElementById("report-links");
  const record = () => window.evaluationShown.push({ text: text.textContent, linksHidden: links.hidden });
  new MutationObserver(record).observe(text, { childList: true, characterData: true, subtree: true });
});
"""


@pytest.mark.slow
def test_the_demo_preset_runs_to_100_percent_live_and_opens_its_report_figures_comparison_and_viewer(watched, server):
    page = watched.page
    page.add_init_script(RECORD_EVALUATION)
    page.goto(server.url + "/")
    page.click("text=New experiment")
    page.select_option("#preset", "demo")
    expect(page.locator('input[name="variants"]:checked')).to_have_count(5)
    page.fill("#config-episodes", "2")  # the demo preset, smaller
    page.fill("#config-steps_per_episode", "6")  # a PCA of the first episode needs > latent_dim pairs
    page.click("#submit")
    page.wait_for_url("**/ui/experiments/*")
    expect(page.locator("#experiment-progress-text")).to_contain_text("/10 episodes")
    assert "(100 %)" not in page.locator("#experiment-progress-text").text_content()  # it ran after this load
    expect(page.locator("#experiment-progress-text")).to_contain_text("10/10 episodes (100 %)")
    expect(page.locator("#experiment-status")).to_have_text("succeeded")
    expect(page.locator("body")).to_have_attribute("data-ended", "true")
    expect(page.locator('tr[data-run] [data-live="status"]')).to_have_text(["succeeded"] * 5)
    expect(page.locator('tr[data-run] [data-metric="joint_grid_cells"]').first).not_to_be_empty()
    experiment_page = page.url

    # The evaluation's jobs done of its total while they ran, the report's links only once it is stored.
    expect(page.locator("#report-link")).to_be_visible()
    expect(page.locator("#evaluation-status")).to_have_text("succeeded")
    expect(page.locator("#report-pending")).to_be_hidden()
    shown = page.evaluate("window.evaluationShown")
    counts = [re.fullmatch(r"(\d+) of (\d+) jobs done", s["text"]) for s in shown]
    assert shown and all(counts), shown
    done, total = int(counts[-1][1]), int(counts[-1][2])
    assert done == total > 1 and not shown[-1]["linksHidden"]
    assert any(int(m[1]) < int(m[2]) and s["linksHidden"] for m, s in zip(counts, shown, strict=True)), shown
    page.click("#report-link")
    expect(page.locator("h1")).to_have_text("Experiment report: demo")
    expect(page.locator("figure img")).to_have_count(len(FIGURE_NAMES))
    page.goto(experiment_page)
    with page.expect_navigation() as figure:
        page.locator("a.figure-link").first.click()
    assert figure.value.ok and figure.value.headers["content-type"] == "image/png"

    page.goto(experiment_page)
    page.click("text=with other experiments")
    page.select_option('select[name="measure"]', "ee_voxels")
    page.click('form.compare button[type="submit"]')
    # Its report at the last checkpoint alone is not the experiment's: asked for now, and the page
    # loads again by itself until it is there.
    expect(page.locator(".field-error").first).to_contain_text("being computed")
    expect(page.locator("body")).to_have_attribute("data-reload-after", re.compile(r"\d+"))
    expect(page.locator("table.comparison tbody tr")).to_have_count(5)  # the strategies side by side
    expect(page.locator("#comparison-figure rect")).to_have_count(5)

    page.goto(experiment_page)
    page.locator("tr[data-run] td a").first.click()  # the first run's page
    expect(page.locator("#episodes tr")).to_have_count(2)
    page.click("#viewer-link")
    expect(page.locator("body")).to_have_attribute("data-viewer", "started")
    box = page.locator("canvas#viewer").bounding_box()
    assert box["width"] > 100 and box["height"] > 100


def test_a_hostile_name_shows_as_text_on_every_page_and_never_runs(watched, server):
    with server.client() as client:
        body = {
            "name": HOSTILE,
            "variants": ["uniform"],
            "seeds": [0],
            "config": {"episodes": 1, "steps_per_episode": 6},
        }
        exp = client.post("/experiments", json=body).json()
        wait_for(lambda: client.get(f"/experiments/{exp['id']}").json()["status"] == "succeeded", SLOW_SECONDS)
    page = watched.page
    pages = {
        "/?name=script": f'tr[data-experiment="{exp["id"]}"] td a',
        f"/ui/experiments/{exp['id']}": "h1",
        f"/ui/runs/{exp['runs'][0]['id']}": "main p a",
        f"/ui/compare?experiment={exp['id']}": "table.comparison th",  # it loads again until its report is there
        f"/experiments/{exp['id']}/report?format=html": "h1",
    }
    for path, where in pages.items():
        page.goto(server.url + path)
        expect(page.locator(where).filter(has_text=HOSTILE).first).to_be_visible()
        assert page.locator("script", has_text="alert").count() == 0
    page.goto(server.url + f"/ui/experiments/{exp['id']}/viewer")
    expect(page.locator(".title")).to_have_text(HOSTILE)
    expect(page).to_have_title(f"{HOSTILE} · viewer · sanex")


# viewer.js keeps the viewer's WebHandle to itself: this keeps it on the page too, so that a test
# can ask the viewer what it holds (its active recording, encoded as an .rrd).
KEEP_VIEWER_HANDLE = """
document.addEventListener("DOMContentLoaded", () => {
  if (typeof wasm_bindgen === "undefined") return;
  const start = wasm_bindgen.WebHandle.prototype.start;
  wasm_bindgen.WebHandle.prototype.start = function (canvas) {
    window.viewerHandle = this;
    return start.call(this, canvas);
  };
});
"""
VIEWER_RECORDING = """
async () => {
  let bytes;
  try {
    bytes = window.viewerHandle.save_recording();
  } catch (error) {
    return null;  // no recording yet
  }
  const url = await new Promise((done) => {
    const reader = new FileReader();
    reader.onload = () => done(reader.result);
    reader.readAsDataURL(new Blob([bytes]));
  });
  return url.slice(url.indexOf(",") + 1);
}
"""


def viewer_recording(page, path):
    """What the page's viewer holds as its active recording, written to ``path``: its stores
    and its chunks by entity (tests.helpers.rrd.by_entity); None while it holds none."""
    encoded = page.evaluate(VIEWER_RECORDING)
    if encoded is None:
        return None
    path.write_bytes(base64.b64decode(encoded))
    return RrdReader(path).recordings(), rrd.by_entity(rrd.chunks(path, streaming=True))


def test_a_running_run_streams_live_into_the_viewer_from_its_page(watched, server, tmp_path):
    """The viewer opened from a running run's page follows the run (it holds more episodes later
    than at first) and, once the run has ended, holds the run's own recording: the robot, and
    every stored episode once, its end-effector trail, actions and joint transforms as stored."""
    config = {"episodes": 1000, "steps_per_episode": 2}
    trail = "/end_effector/trail"

    def held():
        return viewer_recording(watched.page, tmp_path / "viewer.rrd")

    def trail_points(recording) -> int:
        return rrd.rows(recording[1], trail) if recording else 0

    with server.client() as client:
        body = {"name": "live", "variants": ["pca"], "seeds": [0], "config": config}
        run_id = client.post("/experiments", json=body).json()["runs"][0]["id"]
        wait_for(lambda: client.get(f"/runs/{run_id}").json()["episodes_done"] > 0, SLOW_SECONDS, what="an episode")
        stream = urlsplit(client.get(f"/runs/{run_id}/live").json()["url"])
        watched.allowed.add(f"http://{stream.netloc}")  # the run's live stream, a port the service opened for it
        try:
            page = watched.page
            page.add_init_script(KEEP_VIEWER_HANDLE)
            page.goto(server.url + f"/ui/runs/{run_id}")
            page.click("#live-link")
            expect(page.locator("body")).to_have_attribute("data-viewer", "started")
            first = wait_for(lambda: trail_points(held()), SLOW_SECONDS, what="the viewer to hold an episode")
            wait_for(lambda: trail_points(held()) > first, SLOW_SECONDS, what="the viewer to follow the run")
        finally:
            client.post(f"/runs/{run_id}/cancel")
        wait_for(lambda: client.get(f"/runs/{run_id}").json()["status"] == "cancelled", SLOW_SECONDS, what="the end")
        stored = served_pairs(client, run_id)

    previous: dict[str, int] = {}

    def settled():
        """The recording once the viewer holds the whole run and nothing more arrives."""
        nonlocal previous
        recording = held()
        counts = {path: sum(c.num_rows for c in chunks) for path, chunks in recording[1].items()}
        still, previous = counts == previous, counts
        return recording if still and trail_points(recording) >= stored.num_rows else None

    recordings, grouped = wait_for(settled, SLOW_SECONDS, interval=1.0, what="the viewer to hold the whole run")
    assert [(r.application_id, r.recording_id) for r in recordings] == [(APP_RUN, run_id)]
    assert any(path.startswith("/robot/lbr_iiwa/visual_geometries/") for path in grouped)  # the robot's meshes
    positions = np.array([row[0] for row in rrd.column(grouped, trail, "Points3D:positions")])
    np.testing.assert_array_equal(
        positions, np.column_stack([stored.column(c).to_numpy() for c in EE]).astype(np.float32)
    )
    for name in A:
        actions = [row[0] for row in rrd.column(grouped, f"/actions/{name}", "Scalars:scalars")]
        assert actions == stored.column(name).to_pylist(), name
    control_steps = stored.num_rows * ExperimentConfig(**config).control_steps_per_decision
    for k in range(1, N_JOINTS + 1):
        times = rrd.column(grouped, f"/robot/joints/lbr_iiwa_joint_{k}", "sim_time")
        assert len(set(times)) == len(times) == control_steps, k  # every control step once
    box = page.locator("canvas#viewer").bounding_box()
    assert box["width"] > 100 and box["height"] > 100
