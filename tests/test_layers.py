"""One layer order for the whole tree: no import runs up it, no import cycle between packages.

The order is the table :data:`LAYERS` below, and the README's package table is generated from
it (``python tests/test_layers.py --write`` rewrites it; the test fails while they differ).
Every module of ``rtdom/`` and ``tools/`` is read with :mod:`ast` — imports at the top, inside
functions and under ``if TYPE_CHECKING:`` alike — and mapped to its layer by the longest
matching name in the table. A module imports only from its own layer or below.

Cycles are checked twice: between the table's rows (the "packages": a row such as
``rtdom/runtime/`` + ``rtdom/config.py`` is one unit), over every import; and between single
modules, over the imports that run (``if TYPE_CHECKING:`` blocks run only under a type
checker, so a type-only import back is not a cycle at run time).

This replaces the per-package layering tests that lived under ``tests/control/`` and
``tests/perception/``.
"""

from __future__ import annotations

import ast
import sys
from collections import defaultdict
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Row:
    """One row of the package table: ``layer``, module prefixes (dotted), what the row owns.

    ``peers``: the other rows of the same layer this row may import (by their first module).
    Rows of one layer are independent unless listed: controllers and perception stay pure
    computation that imports neither the transport nor each other.
    """

    layer: int
    modules: tuple[str, ...]
    owns: str
    peers: tuple[str, ...] = ()


#: The layer order, bottom to top (DESIGN.md, "Packages"). Module names are dotted prefixes:
#: ``rtdom.world`` covers ``rtdom/world/*``; ``rtdom`` alone is the package's ``__init__``.
LAYERS: tuple[Row, ...] = (
    Row(
        0,
        ("rtdom", "rtdom.schema", "rtdom.stats", "rtdom.vocabulary"),
        "declarative config schema; latency statistics (p50/p99/max) and the figures report of benchmarks, reports and training; the shared vocabulary (goal mode, daemon mode, event kind)",
    ),
    Row(
        1,
        ("rtdom.control",),
        "controllers: FO-GPR (Cholesky factor + drift check), standard GPR baseline, adaptive Jacobian, linear servo, random forest (goal-free policy), visual feedback dictionary; versioned model files; registry",
    ),
    Row(
        1,
        ("rtdom.perception",),
        "manual point features, HOW (768-D), HOG, colour histograms, marker tracking; composable feature specs; the ChArUco board, its detection and the eye-to-hand solve",
        peers=("rtdom.world",),
    ),
    Row(
        1,
        ("rtdom.motion",),
        "the YuMi description table (URDF/MJCF generated from it), pinocchio FK/Jacobians/IK, Ruckig smoothing, the servo core (Ruckig, reference guard, target watchdog), safety envelope",
    ),
    Row(
        1,
        ("rtdom.transport",),
        "versioned msgpack messages, Zenoh sessions and keys, shared-memory seqlock channel and its layouts, channel follower, access control",
    ),
    Row(
        1,
        ("rtdom.world",),
        "what the simulated world is: the `[world]` config, object facts, marker colours and radius, the scripted human",
    ),
    Row(
        2,
        ("rtdom.hal",),
        "the MuJoCo world built from the world's facts (scene, camera, physics, the calibration board on a gripper), arm-backend interface and fake, sim backend, EGM sensor side and robot emulator, the controller over RWS (rtdom robot)",
    ),
    Row(
        3,
        ("rtdom.runtime", "rtdom.config"),
        "loop clock, deadline monitor, controller loop, daemon, servo, sim and perception processes, lockstep, goals, run recordings (MCAP), reports, the live Foxglove view; the top-level config composing every section",
    ),
    Row(
        4,
        ("rtdom.tasks",),
        "the paper's online-control task catalogue and its suite (`rtdom eval control`), the visual-feedback-dictionary experiments (`rtdom eval dictionary`), the three cloth tasks and their expert, goal shapes, DAgger, closed-loop tracking of the trained forest, recordings, the demo, the camera calibration (`rtdom calibrate camera`, `--live` on a running deployment)",
    ),
    Row(
        4,
        ("rtdom.benchmarks", "tools"),
        "benchmarks (`tools/bench_NAME.py` = `rtdom bench NAME`), the config-reference generator",
        peers=("rtdom.tasks",),
    ),
    Row(4, ("rtdom.cli",), "the `rtdom` command line", peers=("rtdom.tasks", "rtdom.benchmarks")),
)

#: Violations that other parts of issue 14 remove, each named by (importer, imported). The
#: lead empties this list when the branches are merged; a listed pair that no longer occurs
#: fails the test, so the list cannot go stale.
KNOWN_UNTIL_MERGED: frozenset[tuple[str, str]] = frozenset()

README_BEGIN = "<!-- package table: generated from tests/test_layers.py, do not edit -->"
README_END = "<!-- end of package table -->"


@dataclass(frozen=True)
class Import:
    """``importer`` imports ``imported`` (both dotted module names) at ``line``.

    ``typing_only``: under ``if TYPE_CHECKING:`` (runs only under a type checker).
    """

    importer: str
    imported: str
    line: int
    typing_only: bool


def module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def module_files(root: Path) -> dict[str, Path]:
    """Every module of ``rtdom/`` and ``tools/`` under ``root``, by dotted name."""
    files: dict[str, Path] = {}
    for top in ("rtdom", "tools"):
        for path in sorted((root / top).rglob("*.py")):
            files[module_name(root, path)] = path
    return files


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _walk(node: ast.AST, typing_only: bool = False) -> Iterator[tuple[ast.AST, bool]]:
    """Every node below ``node`` with whether it sits under ``if TYPE_CHECKING:``."""
    for child in ast.iter_child_nodes(node):
        if isinstance(child, ast.If) and _is_type_checking(child.test):
            for stmt in child.body:
                yield stmt, True
                yield from _walk(stmt, True)
            for stmt in child.orelse:
                yield stmt, typing_only
                yield from _walk(stmt, typing_only)
            continue
        yield child, typing_only
        yield from _walk(child, typing_only)


def _resolve(name: str, modules: Iterable[str]) -> str | None:
    """The module of the tree that importing ``name`` loads (longest existing prefix)."""
    known = set(modules)
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        candidate = ".".join(parts[:n])
        if candidate in known:
            return candidate
    return None


def scan(root: Path) -> tuple[dict[str, Path], list[Import]]:
    """The modules under ``root`` and every import between two of them."""
    files = module_files(root)
    found: list[Import] = []
    for mod, path in files.items():
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node, typing_only in _walk(tree):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                    stem = ".".join(base + ([node.module] if node.module else []))
                else:
                    stem = node.module or ""
                # ``from pkg import name``: name is a submodule or an attribute of pkg.
                targets = [f"{stem}.{a.name}" for a in node.names]
            for t in targets:
                target = _resolve(t, files)
                if target is not None and target != mod:
                    found.append(Import(mod, target, node.lineno, typing_only))  # type: ignore[attr-defined]
    return files, found


def row_of(module: str, rows: tuple[Row, ...] = LAYERS) -> Row | None:
    """The row whose longest module prefix matches ``module``."""
    best: tuple[int, Row] | None = None
    for row in rows:
        for prefix in row.modules:
            if (module == prefix or module.startswith(prefix + ".")) and (
                best is None or len(prefix) > best[0]
            ):
                best = (len(prefix), row)
    return None if best is None else best[1]


def _unit(row: Row) -> str:
    return row.modules[0]


def _rows(imports: Iterable[Import], rows: tuple[Row, ...]) -> Iterator[tuple[Import, Row, Row]]:
    """Each import with the rows of its importer and of the module it imports."""
    for imp in imports:
        a, b = row_of(imp.importer, rows), row_of(imp.imported, rows)
        assert a is not None and b is not None
        yield imp, a, b


def upward_imports(imports: Iterable[Import], rows: tuple[Row, ...] = LAYERS) -> list[str]:
    """One line per import that runs up the order: importer, imported, both layers, line."""
    found = (
        f"{imp.importer} (layer {a.layer}) imports {imp.imported} (layer {b.layer}) "
        f"at line {imp.line}"
        for imp, a, b in _rows(imports, rows)
        if b.layer > a.layer
    )
    return list(dict.fromkeys(found))  # one line per import statement, in order


def peer_imports(imports: Iterable[Import], rows: tuple[Row, ...] = LAYERS) -> list[str]:
    """One line per import between two rows of one layer that the importer does not list."""
    found = (
        f"{imp.importer} imports {imp.imported} (both layer {a.layer}; "
        f"{_unit(a)} lists peers {list(a.peers)}) at line {imp.line}"
        for imp, a, b in _rows(imports, rows)
        if a.layer == b.layer and a is not b and _unit(b) not in a.peers
    )
    return list(dict.fromkeys(found))


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one node (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    nodes = set(edges) | {w for ws in edges.values() for w in ws}
    for v in sorted(nodes):
        if v not in index:
            visit(v)
    return out


def _explain(cycle: list[str], imports: list[Import], key) -> str:  # type: ignore[no-untyped-def]
    """The cycle's members and, per pair of them that imports the other, the first import."""
    members = set(cycle)
    first: dict[tuple[str, str], Import] = {}
    for i in sorted(imports, key=lambda i: (i.importer, i.line)):
        a, b = key(i.importer), key(i.imported)
        if a in members and b in members and a != b:
            first.setdefault((a, b), i)
    why = [f"{i.importer} -> {i.imported} (line {i.line})" for _, i in sorted(first.items())]
    return f"{' <-> '.join(cycle)}: " + "; ".join(why)


def package_cycles(imports: list[Import], rows: tuple[Row, ...] = LAYERS) -> list[str]:
    """Cycles between the table's rows, over every import (type-only ones too)."""

    def key(m: str) -> str:
        row = row_of(m, rows)
        assert row is not None
        return _unit(row)

    edges: dict[str, set[str]] = defaultdict(set)
    for imp in imports:
        a, b = key(imp.importer), key(imp.imported)
        if a != b:
            edges[a].add(b)
    return [_explain(c, imports, key) for c in _cycles(edges)]


def module_cycles(imports: list[Import]) -> list[str]:
    """Cycles between single modules, over the imports that run (not ``TYPE_CHECKING``)."""
    running = [i for i in imports if not i.typing_only]
    edges: dict[str, set[str]] = defaultdict(set)
    for imp in running:
        edges[imp.importer].add(imp.imported)
    return [_explain(c, running, lambda m: m) for c in _cycles(edges)]


def _pairs(lines: list[str]) -> set[tuple[str, str]]:
    """(importer, imported) of upward-import report lines."""
    out = set()
    for line in lines:
        words = line.split()
        out.add((words[0], words[words.index("imports") + 1]))
    return out


def readme_table(rows: tuple[Row, ...] = LAYERS) -> str:
    """The README's package table, generated from :data:`LAYERS`."""

    def path(m: str) -> str:
        if m == "rtdom":
            return "`rtdom/__init__.py`"
        p = m.replace(".", "/")
        return f"`{p}/`" if (ROOT / p).is_dir() else f"`{p}.py`"

    lines = ["| layer | package | owns | also imports (same layer) |", "|---|---|---|---|"]
    for row in rows:
        mods = ", ".join(path(m) for m in row.modules if m != "rtdom")
        peers = ", ".join(path(m) for m in row.peers)
        lines.append(f"| {row.layer} | {mods} | {row.owns} | {peers} |")
    return "\n".join(lines)


def _readme_section(text: str) -> tuple[int, int]:
    begin = text.index(README_BEGIN) + len(README_BEGIN)
    return begin, text.index(README_END, begin)


# ------------------------------------------------------------------------------- the tests
@pytest.fixture(scope="module")
def tree() -> tuple[dict[str, Path], list[Import]]:
    return scan(ROOT)


def test_every_module_has_a_layer(tree: tuple[dict[str, Path], list[Import]]) -> None:
    files, _ = tree
    assert len(files) > 80
    missing = sorted(m for m in files if row_of(m) is None)
    assert not missing, f"modules with no row in LAYERS (add them to the table): {missing}"


def test_every_row_names_modules_that_exist(tree: tuple[dict[str, Path], list[Import]]) -> None:
    files, _ = tree
    for row in LAYERS:
        for prefix in row.modules:
            assert any(m == prefix or m.startswith(prefix + ".") for m in files), prefix


def test_no_import_runs_up_the_layer_order(tree: tuple[dict[str, Path], list[Import]]) -> None:
    _, imports = tree
    found = upward_imports(imports)
    new = [line for line in found if tuple(_pairs([line]))[0] not in KNOWN_UNTIL_MERGED]
    assert not new, "imports up the layer order:\n" + "\n".join(new)
    stale = KNOWN_UNTIL_MERGED - _pairs(found) - _pairs(peer_imports(imports))
    assert not stale, f"KNOWN_UNTIL_MERGED lists imports that no longer occur: {sorted(stale)}"


def test_rows_of_one_layer_import_only_their_listed_peers(
    tree: tuple[dict[str, Path], list[Import]],
) -> None:
    _, imports = tree
    found = [
        line for line in peer_imports(imports) if tuple(_pairs([line]))[0] not in KNOWN_UNTIL_MERGED
    ]
    assert not found, "imports between rows of one layer that are not peers:\n" + "\n".join(found)


def test_no_import_cycle_between_packages(tree: tuple[dict[str, Path], list[Import]]) -> None:
    _, imports = tree
    found = package_cycles(imports)
    assert not found, "import cycles between packages:\n" + "\n".join(found)


def test_no_import_cycle_between_modules(tree: tuple[dict[str, Path], list[Import]]) -> None:
    _, imports = tree
    found = module_cycles(imports)
    assert not found, "import cycles between modules:\n" + "\n".join(found)


def test_readme_package_table_is_generated_from_the_layers() -> None:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    begin, end = _readme_section(text)
    assert text[begin:end].strip() == readme_table(), (
        "README package table is stale: run python tests/test_layers.py --write"
    )


# ------------------------------------------------------ the checker catches what it should
def _plant(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")


def test_a_planted_lazy_upward_import_is_named_with_both_layers(tmp_path: Path) -> None:
    _plant(
        tmp_path,
        {
            "rtdom/__init__.py": "",
            "rtdom/control/__init__.py": "",
            "rtdom/control/fogpr.py": "def f():\n    from rtdom.runtime import loop\n",
            "rtdom/runtime/__init__.py": "",
            "rtdom/runtime/loop.py": "from rtdom.control.fogpr import f\n",
            "tools/__init__.py": "",
        },
    )
    _, imports = scan(tmp_path)
    assert upward_imports(imports) == [
        "rtdom.control.fogpr (layer 1) imports rtdom.runtime.loop (layer 3) at line 2"
    ]
    cycles = package_cycles(imports)
    assert len(cycles) == 1 and cycles[0].startswith("rtdom.control <-> rtdom.runtime")


def test_a_planted_import_of_a_same_layer_non_peer_is_named(tmp_path: Path) -> None:
    _plant(
        tmp_path,
        {
            "rtdom/__init__.py": "",
            "rtdom/control/__init__.py": "",
            "rtdom/control/fogpr.py": "import rtdom.transport.session\n",
            "rtdom/transport/__init__.py": "",
            "rtdom/transport/session.py": "",
            "tools/__init__.py": "",
        },
    )
    assert peer_imports(scan(tmp_path)[1]) == [
        "rtdom.control.fogpr imports rtdom.transport.session (both layer 1; rtdom.control "
        "lists peers []) at line 1"
    ]


def test_a_module_cycle_counts_unless_one_side_is_type_only(tmp_path: Path) -> None:
    files = {
        "rtdom/__init__.py": "",
        "rtdom/perception/__init__.py": "",
        "rtdom/perception/config.py": "def v():\n    from rtdom.perception.spec import b\n",
        "rtdom/perception/spec.py": "from rtdom.perception.config import C\n",
        "tools/__init__.py": "",
    }
    _plant(tmp_path, files)
    assert module_cycles(scan(tmp_path)[1]) == [
        "rtdom.perception.config <-> rtdom.perception.spec: "
        "rtdom.perception.config -> rtdom.perception.spec (line 2); "
        "rtdom.perception.spec -> rtdom.perception.config (line 1)"
    ]
    _plant(
        tmp_path,
        {
            "rtdom/perception/spec.py": (
                "from typing import TYPE_CHECKING\n"
                "if TYPE_CHECKING:\n    from rtdom.perception.config import C\n"
            )
        },
    )
    assert module_cycles(scan(tmp_path)[1]) == []


def _write_readme() -> None:
    path = ROOT / "README.md"
    text = path.read_text(encoding="utf-8")
    begin, end = _readme_section(text)
    path.write_text(text[:begin] + "\n" + readme_table() + "\n" + text[end:], encoding="utf-8")


if __name__ == "__main__":
    if sys.argv[1:] == ["--write"]:
        _write_readme()
    else:
        print(readme_table())
