"""What a run records about where it came from: code version and package versions."""

from __future__ import annotations

import functools
import subprocess
from importlib import metadata
from pathlib import Path

PACKAGES = (
    "sanex",
    "numpy",
    "scipy",
    "numba",
    "torch",
    "pybullet",
    "cma",
    "colorednoise",
    "scikit-learn",
    "pyarrow",
    "duckdb",
    "fastapi",
    "pydantic",
    "rerun-sdk",
)


@functools.cache
def code_version() -> str:
    """The git commit of the source tree (``+dirty`` when it has uncommitted changes), else the package version."""
    root = Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True, timeout=5
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=5,
        ).stdout.strip()
        return commit + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return package_versions().get("sanex", "unknown")


@functools.cache
def package_versions() -> dict[str, str]:
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return versions
