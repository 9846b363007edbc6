"""Does this tree's HTTP API differ from another commit's? Their OpenAPI documents, route by route.

    .venv/bin/python tools/openapi_diff.py REV

Each tree's document is built in a child process from that tree's app factory, without starting
the app: ``service.api.app:create_app`` with ``service.api.settings.Settings`` since the service
was split into rooms, ``service.app`` and ``service.settings`` before (the first of them the tree
has). Documentation text is left out of the comparison: the ``description``, ``summary`` and
``title`` of the document, its operations, parameters and schemas. Printed: each route (method
and path) only one tree has, and each route whose operation differs, with every difference as a
JSON pointer into the operation (its schemas' ``$ref``s resolved, so a change of a schema shows
at every route that uses it) and both values; then the schemas' names only one tree has, and
any other difference of the document. Exit status 1 if anything differs, 0 if not.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from tools.other_tree import commit, enter, run_child, worktree  # noqa: E402

FACTORIES = (("service.api.app", "service.api.settings"), ("service.app", "service.settings"))
DOCUMENTATION = {"description", "summary", "title"}
# Objects whose keys are names (of paths, properties, schemas, status codes, media types, ...),
# not OpenAPI's fields: a property named "title" is not documentation.
NAMED = {"paths", "properties", "patternProperties", "schemas", "responses", "content", "headers", "examples"}
NAMED |= {"securitySchemes", "parameters", "requestBodies", "links", "callbacks", "encoding", "$defs"}
METHODS = ("get", "put", "post", "delete", "options", "head", "patch", "trace")
MISSING = object()  # a value one side lacks


def child(tree: str) -> None:
    """``tree``'s OpenAPI document, printed as one JSON line."""
    enter(tree)
    for app_module, settings_module in FACTORIES:
        try:
            create_app = importlib.import_module(app_module).create_app
            settings = importlib.import_module(settings_module).Settings
        except ModuleNotFoundError as error:  # this tree's layout is another; a missing dependency is not
            if error.name is None or not app_module.startswith(error.name):
                raise
            continue
        with tempfile.TemporaryDirectory(prefix="sanex-openapi-") as data:
            print(json.dumps(create_app(settings(data_dir=Path(data))).openapi()))
        return
    raise SystemExit(f"{tree} has none of the app factories {', '.join(m for m, _ in FACTORIES)}")


def undocumented(value: Any, names: bool = False) -> Any:
    """``value`` without documentation text; ``names``: the keys of this object are names."""
    if isinstance(value, dict):
        return {
            key: undocumented(item, names=not names and key in NAMED)
            for key, item in value.items()
            if names or key not in DOCUMENTATION
        }
    if isinstance(value, list):
        return [undocumented(item) for item in value]
    return value


def resolved(value: Any, schemas: dict[str, Any], seen: tuple[str, ...] = ()) -> Any:
    """``value`` with each ``{"$ref": "#/components/schemas/X"}`` replaced by schema X (a ref back
    into a schema being resolved stays a ref)."""
    if isinstance(value, dict):
        ref = value.get("$ref")
        if isinstance(ref, str) and ref.startswith("#/components/schemas/"):
            name = ref.rsplit("/", 1)[1]
            if name in seen or name not in schemas:
                return value
            return resolved(schemas[name], schemas, (*seen, name))
        return {key: resolved(item, schemas, seen) for key, item in value.items()}
    if isinstance(value, list):
        return [resolved(item, schemas, seen) for item in value]
    return value


def keyed(items: list) -> dict | list:
    """A list of parameters as an object keyed by "in name" (their order is not the API's)."""
    if items and all(isinstance(p, dict) and {"in", "name"} <= p.keys() for p in items):
        return {f"{p['in']} {p['name']}": p for p in items}
    return items


def differences(before: Any, after: Any, pointer: str = "") -> list[tuple[str, Any, Any]]:
    """(JSON pointer, before, after) for each place where ``before`` and ``after`` differ."""
    if isinstance(before, list) and isinstance(after, list):
        before, after = keyed(before), keyed(after)
    if isinstance(before, dict) and isinstance(after, dict):
        found = []
        for key in [*before, *(k for k in after if k not in before)]:
            step = f"{pointer}/{str(key).replace('~', '~0').replace('/', '~1')}"
            found += differences(before.get(key, MISSING), after.get(key, MISSING), step)
        return found
    if isinstance(before, list) and isinstance(after, list) and len(before) == len(after):
        return [
            d for i, (b, a) in enumerate(zip(before, after, strict=True)) for d in differences(b, a, f"{pointer}/{i}")
        ]
    return [] if before == after else [(pointer or "/", before, after)]


def shown(value: Any, width: int = 100) -> str:
    if value is MISSING:
        return "(none)"
    text = json.dumps(value, sort_keys=True)
    return text if len(text) <= width else text[: width - 3] + "..."


def operations(document: dict) -> dict[str, Any]:
    """Each route's operation, "METHOD /path", with its schemas resolved."""
    schemas = document.get("components", {}).get("schemas", {})
    return {
        f"{method.upper()} {path}": resolved(item[method], schemas)
        for path, item in document.get("paths", {}).items()
        for method in METHODS
        if method in item
    }


def compare(before: dict, after: dict, names: tuple[str, str]) -> int:
    """Print how ``after`` differs from ``before`` (both without documentation); the number of differences."""
    old, new = names
    count = 0
    routes_before, routes_after = operations(before), operations(after)
    for route in [*routes_before, *(r for r in routes_after if r not in routes_before)]:
        if route not in routes_after or route not in routes_before:
            print(f"{route}: only in {old if route in routes_before else new}")
            count += 1
            continue
        found = differences(routes_before[route], routes_after[route])
        if found:
            print(f"{route}: changed")
            for pointer, b, a in found:
                print(f"  {pointer}: {shown(b)} -> {shown(a)}")
            count += len(found)
    schemas_before, schemas_after = ({*d.get("components", {}).get("schemas", {})} for d in (before, after))
    for name in sorted(schemas_before ^ schemas_after):
        print(f"schema {name}: only in {old if name in schemas_before else new}")
        count += 1

    def rest(document: dict) -> dict:
        components = {k: v for k, v in document.get("components", {}).items() if k != "schemas"}
        return {k: v for k, v in document.items() if k not in ("paths", "components")} | {"components": components}

    for pointer, b, a in differences(rest(before), rest(after)):
        print(f"document {pointer}: {shown(b)} -> {shown(a)}")
        count += 1
    return count


def main(argv: list[str] | None = None) -> int:
    if argv is None and sys.argv[1:2] == ["--child"]:
        child(sys.argv[2])
        return 0
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rev", help="the commit to compare this tree with, e.g. pre-renovation")
    args = parser.parse_args(argv)
    try:
        rev = commit(args.rev)
    except ValueError as error:
        parser.error(f"rev: {error}")
    with worktree(rev) as other:
        theirs = run_child(__file__, other)
    ours = run_child(__file__, ROOT)
    names = (f"{args.rev} ({rev[:7]})", "this tree")
    print(f"OpenAPI of {names[0]} against {names[1]}, documentation text aside: {len(operations(ours))} routes here")
    count = compare(undocumented(theirs), undocumented(ours), names)
    print("no differences" if not count else f"{count} difference(s)")
    return 1 if count else 0


if __name__ == "__main__":
    sys.exit(main())
