"""The fixtures every test module may use: the installed CLI, real `sanex serve`s, a client of
a module's `server`, and an environment for the rerun CLI; and what the markers of
pyproject.toml ask of the machine. Plain helpers live in tests/helpers."""

import importlib.util
import os

import pytest

from tests.helpers.browser import CHROMIUM
from tests.helpers.server import SANEX, Server


def pytest_runtest_setup(item: pytest.Item) -> None:
    """A test marked `browser` or `ray` fails, never skips, where what it needs is missing (CI
    must run it): elsewhere deselect it, e.g. ``-m "not browser"``. A `viewer` test runs only
    when asked for: few machines have the Vulkan adapter it needs."""
    if item.get_closest_marker("browser") and not os.path.exists(CHROMIUM):
        pytest.fail(f'{CHROMIUM} is missing (.ci/run installs Debian\'s chromium); deselect with -m "not browser"')
    if item.get_closest_marker("ray") and importlib.util.find_spec("ray") is None:
        pytest.fail('the `ray` extra is missing (bash scripts/setup.sh installs it); deselect with -m "not ray"')
    if item.get_closest_marker("viewer") and os.environ.get("SANEX_VIEWER_TESTS") != "1":
        pytest.skip("needs a Vulkan adapter (GPU or lavapipe); set SANEX_VIEWER_TESTS=1")


@pytest.fixture
def sanex_cmd():
    """The installed console script, as a newcomer would call it."""
    assert os.path.exists(SANEX), "install the project first: pip install -e '.[test]'"
    return SANEX


@pytest.fixture(scope="module")
def serve(tmp_path_factory):
    """The one server factory: ``serve(data_dir=None, *, timeout=60.0, **options)`` starts a real
    `sanex serve` (real uvicorn, real worker processes) with tests.helpers.server.Server's options
    (workers, port, env, extra_args, ready) and returns it once it is up; a fresh temporary data
    directory unless one is given. Every one still running at the module's end is stopped."""
    started: list[Server] = []

    def start(data_dir=None, *, timeout: float = 60.0, **options) -> Server:
        server = Server(data_dir or tmp_path_factory.mktemp("serve"), **options)
        started.append(server)
        return server.start(timeout)

    yield start
    for server in reversed(started):
        if server.proc is not None:
            server.stop()


@pytest.fixture
def client(server):
    """An HTTP client of the module's own `server` fixture."""
    with server.client() as c:
        yield c


@pytest.fixture(scope="module")
def rerun_env(tmp_path_factory):
    """Environment for the rerun CLI, with its files in a temporary home."""
    from tests.helpers import rrd  # here, so that a session without recordings never imports rerun

    return rrd.cli_env(tmp_path_factory.mktemp("rerun_home"))
