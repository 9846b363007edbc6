"""`sanex submit` against a real service, and the README's demo command end to end."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import httpx
import pytest

from tests.helpers.server import SANEX, free_port

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def server(serve):
    return serve(workers=2)


def submit(server, *args, timeout=180):
    return subprocess.run(
        [SANEX, "submit", "--url", server.url, *args], capture_output=True, text=True, timeout=timeout
    )


@pytest.mark.slow
def test_submit_waits_with_progress_and_reports_success(server, tmp_path):
    config = tmp_path / "c.json"
    config.write_text(json.dumps({"episodes": 2, "steps_per_episode": 3}))
    proc = submit(server, "--variants", "baseline,pca", "--seeds", "0,1", "--config", str(config), "--name", "cli")
    assert proc.returncode == 0, proc.stderr
    exp_id = proc.stdout.split()[1]
    assert f"experiment {exp_id}: succeeded" in proc.stdout
    assert "2/2" in proc.stderr  # the progress bars reached the end
    with server.client() as c:
        exp = c.get(f"/experiments/{exp_id}").json()
    assert exp["status"] == "succeeded" and len(exp["runs"]) == 4 and exp["name"] == "cli"


def test_submit_no_wait_returns_at_once_and_resubmission_is_idempotent(server, tmp_path):
    config = tmp_path / "c.json"
    config.write_text(json.dumps({"episodes": 1, "steps_per_episode": 2}))
    first = submit(server, "--variants", "uniform", "--seeds", "9", "--config", str(config), "--no-wait")
    again = submit(server, "--variants", "uniform", "--seeds", "9", "--config", str(config), "--no-wait")
    assert first.returncode == again.returncode == 0
    assert "submitted" in first.stdout and "already submitted" in again.stdout
    assert first.stdout.split()[1] == again.stdout.split()[1]


def test_submit_bad_input_exits_2_naming_the_field(server, tmp_path):
    bad = submit(server, "--variants", "baseline,teleport", "--seeds", "0")
    assert bad.returncode == 2 and "variants.1" in bad.stderr
    config = tmp_path / "c.json"
    config.write_text(json.dumps({"episodes": -1}))
    bad = submit(server, "--preset", "demo", "--config", str(config))
    assert bad.returncode == 2 and "config.episodes" in bad.stderr
    assert submit(server, "--variants", "pca", "--seeds", "zero").returncode == 2


def test_submit_to_an_unreachable_service_exits_1():
    proc = subprocess.run(
        [SANEX, "submit", "--preset", "demo", "--url", f"http://127.0.0.1:{free_port()}"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 1 and "cannot reach" in proc.stderr


@pytest.mark.slow
def test_the_readme_demo_command_runs_the_demo_to_completion(tmp_path):
    port = free_port()
    env = {**os.environ, "SANEX_PORT": str(port), "SANEX_DATA_DIR": str(tmp_path / "data")}
    proc = subprocess.Popen(
        ["bash", str(ROOT / "scripts" / "demo.sh")],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    lines = []
    try:
        deadline = time.monotonic() + 300
        for line in proc.stdout:
            lines.append(line)
            if "keeps running" in line or time.monotonic() > deadline:
                break
        text = "".join(lines)
        assert "keeps running" in text and ": succeeded" in text, text[-3000:]
        assert (tmp_path / "data" / "sanex.duckdb").exists()
        health = httpx.get(f"http://127.0.0.1:{port}/health").json()
        assert health["runs"] == {"succeeded": 5}
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(60)
