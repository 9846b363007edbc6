"""Rooms with one purpose, arrows one way: the import rules of the packages."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def modules(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


def test_engine_imports_nothing_of_ours_outside_the_engine():
    for path in modules("engine"):
        names = imports(path)
        assert not names & {"service", "storage", "workers", "evaluation", "benchmarks"}, path
        assert not names & {"fastapi", "uvicorn", "httpx", "duckdb", "rerun", "ray", "matplotlib"}, path


def test_workers_import_no_web_database_or_recording_code():
    for path in modules("workers"):
        assert not imports(path) & {"service", "storage", "fastapi", "duckdb", "rerun", "uvicorn"}, path


def test_evaluation_is_pure_and_imports_only_the_engine_of_ours():
    ours = {"engine", "evaluation", "service", "storage", "workers", "benchmarks"}
    for path in modules("evaluation"):
        names = imports(path)
        assert names & ours <= {"engine", "evaluation"}, path
        assert not names & {"fastapi", "uvicorn", "httpx", "duckdb", "rerun", "ray", "matplotlib"}, path


def test_only_storage_imports_duckdb():
    for package in ("engine", "evaluation", "service", "workers", "benchmarks"):
        for path in modules(package):
            assert "duckdb" not in imports(path), path


def test_storage_knows_nothing_of_the_http_layer_or_the_engine():
    for path in modules("storage"):
        assert not imports(path) & {"service", "workers", "fastapi", "rerun"}, path


def test_every_rerun_import_is_in_one_module():
    users = [
        p
        for pkg in ("engine", "evaluation", "service", "workers", "storage", "benchmarks")
        for p in modules(pkg)
        if "rerun" in imports(p)
    ]
    assert [p.relative_to(ROOT).as_posix() for p in users] == ["service/recording.py"]


def test_ray_is_imported_only_by_its_executor():
    users = [
        p.relative_to(ROOT).as_posix()
        for pkg in ("engine", "evaluation", "service", "workers", "storage", "benchmarks")
        for p in modules(pkg)
        if "ray" in imports(p)
    ]
    assert users in ([], ["workers/ray_executor.py"])


def test_gymnasium_is_imported_only_by_the_gym_environment():
    users = [
        p.relative_to(ROOT).as_posix()
        for pkg in ("engine", "evaluation", "service", "workers", "storage", "benchmarks")
        for p in modules(pkg)
        if "gymnasium" in imports(p)
    ]
    assert users == ["engine/gym_env.py"]


def test_minari_is_imported_only_by_the_export_and_only_when_writing_and_datasets_never():
    """Minari is an optional extra; `datasets` only reads exports back in the tests."""
    users = [
        p.relative_to(ROOT).as_posix()
        for pkg in ("engine", "evaluation", "service", "workers", "storage", "benchmarks")
        for p in modules(pkg)
        if imports(p) & {"minari", "datasets"}
    ]
    assert users == ["service/export.py"]
    tree = ast.parse((ROOT / "service" / "export.py").read_text())
    top = {a.name for node in tree.body if isinstance(node, ast.Import) for a in node.names}
    top |= {node.module for node in tree.body if isinstance(node, ast.ImportFrom) and node.module}
    assert not {name.split(".")[0] for name in top} & {"minari", "datasets"}


QUEUE_METHODS = {
    "claim_next",
    "renew_lease",
    "resume_point",
    "set_worker",
    "finish_attempt",
    "requeue_orphans",
    "expire_leases",
}


def catalog_queue_calls(path: Path) -> list[str]:
    """Calls of the catalog's claim, lease, resume and attempt methods (on ``catalog`` or ``x.catalog``)."""
    calls = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr in QUEUE_METHODS:
            receiver = node.func.value
            name = receiver.id if isinstance(receiver, ast.Name) else getattr(receiver, "attr", None)
            if name == "catalog":
                calls.append(f"{path.relative_to(ROOT).as_posix()}:{node.lineno} {node.func.attr}")
    return calls


def test_only_the_job_manager_claims_leases_resumes_and_ends_attempts():
    calls = [c for pkg in ("service", "workers", "benchmarks") for p in modules(pkg) for c in catalog_queue_calls(p)]
    assert calls and all(c.startswith("service/jobs.py:") for c in calls), calls


def test_no_test_module_imports_another():
    """Shared test code lives in tests/conftest.py (fixtures) and tests/helpers (plain functions); the
    source text is searched, so an import inside a string run by a subprocess counts too."""
    importing = re.compile(r"\b(?:from|import)\s+(?:tests\.)?test_\w+")
    for path in sorted((ROOT / "tests").rglob("*.py")):
        assert not importing.search(path.read_text()), path
