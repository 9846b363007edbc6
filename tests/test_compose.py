"""compose.yaml: valid against the compose specification's JSON schema, and every service's
command is a real `sanex` subcommand with options the CLI knows."""

import subprocess
import sys
from pathlib import Path

import yaml

from service.cli.main import build_parser

ROOT = Path(__file__).resolve().parent.parent


def test_compose_file_validates_against_the_compose_specification():
    cli = Path(sys.executable).with_name("check-jsonschema")
    proc = subprocess.run(
        [str(cli), "--builtin-schema", "vendor.compose-spec", str(ROOT / "compose.yaml")],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_every_service_command_is_a_sanex_command_the_cli_parses():
    compose = yaml.safe_load((ROOT / "compose.yaml").read_text())
    parser = build_parser()
    assert {"api", "worker"} <= compose["services"].keys()
    for name, service in compose["services"].items():
        command = service["command"]
        if command[0] == "ray":  # a Ray node of the "ray" profile, not a sanex process
            assert "ray" in service.get("profiles", []) and command[1] == "start" and "--block" in command, name
            continue
        assert command[0] == "sanex", name
        args = parser.parse_args(command[1:])  # exits 2 (failing the test) on an unknown option
        assert args.func.__name__ == f"cmd_{command[1]}"


def test_the_api_shares_its_data_volume_and_workers_point_at_it():
    compose = yaml.safe_load((ROOT / "compose.yaml").read_text())
    api, worker = compose["services"]["api"], compose["services"]["worker"]
    assert "data:/data" in api["volumes"] and "data" in compose["volumes"]
    assert "http://api:8000" in worker["command"] and worker["deploy"]["replicas"] >= 2


def test_the_ray_profile_runs_the_api_on_a_node_of_its_ray_cluster():
    services = yaml.safe_load((ROOT / "compose.yaml").read_text())["services"]
    head, worker, api = services["ray-head"], services["ray-worker"], services["api-ray"]
    assert all("ray" in s["profiles"] for s in (head, worker, api))
    assert "--head" in head["command"] and "--port=6379" in head["command"]
    assert "--address=ray-head:6379" in worker["command"] and worker["deploy"]["replicas"] >= 2
    args = build_parser().parse_args(api["command"][1:])
    assert (args.executor, args.ray_address) == ("ray", "ray-head:6379")
    assert "ray start --address=ray-head:6379" in " ".join(api["entrypoint"])  # the driver must be a node
    assert not any(v.endswith(":/data") and v.startswith("data:") for v in api["volumes"])  # one writer per file


def test_every_image_copies_every_package_the_project_installs():
    """An image that misses a package builds, then fails at its first import."""
    import tomllib

    include = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]["include"]
    top_level = {pattern.rstrip("*") for pattern in include}
    services = yaml.safe_load((ROOT / "compose.yaml").read_text())["services"]
    dockerfiles = {"Dockerfile": (ROOT / "Dockerfile").read_text()} | {
        name: s["build"]["dockerfile_inline"]
        for name, s in services.items()
        if "dockerfile_inline" in s.get("build", {})
    }
    assert len(dockerfiles) >= 2
    for name, text in dockerfiles.items():
        copied = {line.split()[1] for line in text.splitlines() if line.strip().startswith("COPY ")}
        assert top_level <= copied, (name, top_level - copied)


def test_every_service_bound_beyond_loopback_and_every_worker_has_the_token():
    """`sanex serve --host 0.0.0.0` refuses to start without SANEX_TOKEN, and a worker without
    it is refused by the API: compose passes it from the environment to both."""
    services = yaml.safe_load((ROOT / "compose.yaml").read_text())["services"]
    needing = []
    for name, service in services.items():
        command = service.get("command", [])
        if command[:1] != ["sanex"]:
            continue
        args = build_parser().parse_args(command[1:])
        if args.func.__name__ == "cmd_worker" or (args.func.__name__ == "cmd_serve" and args.host != "127.0.0.1"):
            needing.append(name)
    assert {"api", "worker", "api-ray"} <= set(needing)
    for name in needing:
        assert services[name]["environment"]["SANEX_TOKEN"].startswith("${SANEX_TOKEN:?"), name
