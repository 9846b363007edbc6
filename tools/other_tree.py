"""Another commit's code, run beside this tree's: the commit checked out into a temporary git
worktree, and a script run as a child process with that tree's packages first on ``sys.path``.

A tool that compares trees runs itself as the child, ``SCRIPT --child TREE ARGS...``; the child
calls ``enter(TREE)`` before it imports anything of the project (so ``engine``, ``service`` and
the rest are that tree's) and prints its result as one JSON line, its last.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]  # this tree


def commit(rev: str) -> str:
    """The full hash of the commit ``rev`` names in this repository; ValueError if it names none."""
    out = subprocess.run(
        ["git", "rev-parse", "--verify", "--quiet", f"{rev}^{{commit}}"], cwd=ROOT, capture_output=True, text=True
    )
    if out.returncode != 0:
        raise ValueError(f"{rev!r} is not a commit of this repository")
    return out.stdout.strip()


@contextmanager
def worktree(rev: str) -> Iterator[Path]:
    """The tree of commit ``rev``, checked out (detached) into a temporary directory while the
    block runs, and removed after."""
    sha = commit(rev)
    with tempfile.TemporaryDirectory(prefix="sanex-tree-") as tmp:
        tree = Path(tmp) / sha[:7]
        subprocess.run(
            ["git", "worktree", "add", "--detach", str(tree), sha], cwd=ROOT, check=True, capture_output=True
        )
        try:
            yield tree
        finally:
            subprocess.run(
                ["git", "worktree", "remove", "--force", str(tree)], cwd=ROOT, check=False, capture_output=True
            )


def run_child(script: str | Path, tree: Path, *args: object) -> Any:
    """``script --child TREE ARGS...`` in a fresh interpreter working in ``tree``: the JSON value of
    the last line it prints (lines before it are dropped; its standard error passes through)."""
    out = subprocess.run(
        [sys.executable, str(script), "--child", str(tree), *map(str, args)],
        check=True,
        stdout=subprocess.PIPE,
        text=True,
        cwd=tree,
    ).stdout
    return json.loads(out.strip().splitlines()[-1])


def enter(tree: str | Path) -> None:
    """In a child: ``tree``'s packages before any other on ``sys.path``."""
    sys.path.insert(0, str(tree))
