"""The package's import graph follows its pipeline, bottom up: what every stage shares, then algo < data < deploy <
envs < train, eval < the processes (server, sim_clients, the `dmil` and `dmil-router` commands). A module imports
only from its own stage or an earlier one, no set of modules imports each other in a loop, and no two folders of
one stage import each other. Every import counts: at the top, inside a function (lazy) and under TYPE_CHECKING."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("dmil_deploy", "server", "sim_clients")
# Module-name prefixes by stage (the longest prefix that matches decides).
STAGES: list[tuple[str, ...]] = [
    (  # shared definitions: the wire format and the robot-side client, settings and their errors, embodiments,
        # files, the policy interface, the CLI mechanism
        "dmil_deploy.protocol", "dmil_deploy.client", "dmil_deploy.server_client", "dmil_deploy.fleet",
        "dmil_deploy.settings",
        "dmil_deploy.embodiments", "dmil_deploy.files", "dmil_deploy.policy_interface", "dmil_deploy.cli_args",
        "dmil_deploy.options",
    ),
    ("dmil_deploy.algo",),
    ("dmil_deploy.data",),
    ("dmil_deploy.deploy",),
    ("dmil_deploy.envs",),
    ("dmil_deploy.train", "dmil_deploy.eval"),
    ("server", "sim_clients", "dmil_deploy.cli", "dmil_deploy.router"),
]  # fmt: skip


def stage_of(module: str) -> int:
    if module == "dmil_deploy":  # the package itself (its __init__)
        return 0
    best, rank = -1, None
    for i, prefixes in enumerate(STAGES):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best:
                best, rank = len(prefix), i
    if rank is None:
        raise AssertionError(f"{module}: in no stage of tests/test_import_graph.py; file it in one")
    return rank


def modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def imported_names(module: str, path: Path) -> list[tuple[str, list[str]]]:
    """(the module an import statement reads, the names it may be importing as modules), for every import."""
    out = []
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(a.name, [a.name]) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join([*package.split(".")[: len(package.split(".")) - node.level + 1], base]).strip(".")
            out.append((base, [f"{base}.{a.name}" for a in node.names] + [base]))
    return out


def imports_of(module: str, path: Path, known: set[str]) -> set[str]:
    """The package modules `module` imports, anywhere in its file."""
    found = set()
    for _, names in imported_names(module, path):
        for name in names:
            while name and name not in known:  # `from x import name` names a module or something in x
                name = name.rpartition(".")[0]
            if name and name != module:
                found.add(name)
    return found


def test_every_import_of_the_package_names_a_module_that_exists() -> None:
    mods = modules()
    missing = sorted(
        f"{m} imports {base}"
        for m, path in mods.items()
        for base, _ in imported_names(m, path)
        if base.partition(".")[0] in PACKAGES and base not in mods
    )
    assert not missing, "\n".join(missing)


def graph() -> dict[str, set[str]]:
    mods = modules()
    return {m: imports_of(m, p, set(mods)) for m, p in mods.items()}


def test_no_module_imports_from_a_later_stage() -> None:
    upward = sorted(
        f"{m} (stage {stage_of(m)}) imports {dep} (stage {stage_of(dep)})"
        for m, deps in graph().items()
        for dep in deps
        if stage_of(dep) > stage_of(m)
    )
    assert not upward, "\n".join(upward)


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one member (Tarjan's algorithm, iteratively)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []
    for root in sorted(edges):
        if root in index:
            continue
        work = [(root, iter(sorted(edges[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(edges.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


def folder(module: str) -> str:
    """The folder of a module (dmil_deploy.algo, server, ...); a module at the top of dmil_deploy is its own."""
    parts = module.split(".")
    return ".".join(parts[:2]) if parts[0] == "dmil_deploy" else parts[0]


def test_no_modules_and_no_folders_import_each_other_in_a_loop() -> None:
    edges = graph()
    assert not cycles(edges), cycles(edges)
    folders: dict[str, set[str]] = {}
    for m, deps in edges.items():
        folders.setdefault(folder(m), set()).update(folder(d) for d in deps if folder(d) != folder(m))
    assert not cycles(folders), cycles(folders)


@pytest.mark.parametrize(
    ("source", "expected"),
    [
        ("from dmil_deploy.algo import dmil\n", {"dmil_deploy.algo", "dmil_deploy.algo.dmil"}),
        ("def f():\n    from dmil_deploy.deploy.bundle import Bundle\n", {"dmil_deploy.deploy.bundle"}),
        ("if TYPE_CHECKING:\n    import dmil_deploy.envs.base\n", {"dmil_deploy.envs.base"}),
        ("from . import dmil\n", {"dmil_deploy.algo", "dmil_deploy.algo.dmil"}),
    ],
)
def test_the_graph_sees_every_kind_of_import(tmp_path, source, expected) -> None:
    path = tmp_path / "probe.py"
    path.write_text(source)
    known = {"dmil_deploy.algo", "dmil_deploy.algo.dmil", "dmil_deploy.deploy.bundle", "dmil_deploy.envs.base"}
    assert imports_of("dmil_deploy.algo.probe", path, known) == expected
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
