"""The import rules of docs/architecture.md, checked against the code: the layer table read from
the document, every import between `cst_torchrl` modules (module level and inside functions)
read with `ast`."""

import ast
import re
from functools import lru_cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "architecture.md"


def module_files(package: str) -> dict[str, Path]:
    """``{dotted name: file}`` of every module of ``package`` (a package by its ``__init__.py``)."""
    out = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


MODULES = module_files("cst_torchrl")


def imported(path: Path, name: str, known=MODULES) -> set[str]:
    """The absolute names ``path`` (module ``name``) imports anywhere in it: ``from a import b``
    gives ``a.b`` where that is a module of ``known``, else ``a``."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([node.module] if node.module else []))
            names |= {f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names}
    return names


def owner(name: str) -> str | None:
    """The module of ``MODULES`` that an imported name refers to (its longest known prefix)."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


@lru_cache(maxsize=None)
def graph() -> dict[str, frozenset[str]]:
    """Module -> the `cst_torchrl` modules it imports (itself excluded)."""
    return {m: frozenset(o for o in map(owner, imported(p, m)) if o is not None and o != m) for m, p in MODULES.items()}


def cycles() -> list[set[str]]:
    """The import graph's strongly connected components of more than one module (Tarjan)."""
    g, index, low, stack, on, out = graph(), {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in g[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while not comp or w != v:
                w = stack.pop()
                on.discard(w)
                comp.add(w)
            if len(comp) > 1:
                out.append(comp)

    for v in sorted(g):
        if v not in index:
            visit(v)
    return out


def layer_table() -> list[tuple[int, list[str], list[str]]]:
    """``(level, modules, imports from)`` of each row of the document's layer table, names
    relative to ``cst_torchrl`` (backquoted names in each cell)."""
    lines = DOC.read_text().splitlines()
    start = next(i for i, ln in enumerate(lines) if re.match(r"\s*\| level \| module \| imports from \|", ln))
    rows = []
    for ln in lines[start + 2:]:
        if not ln.strip().startswith("|"):
            break
        level, mods, deps = [c.strip() for c in ln.strip().strip("|").split("|")]
        rows.append((int(level), re.findall(r"`([\w.]+)`", mods), re.findall(r"`([\w.]+)`", deps)))
    return rows


def row_of(module: str, rows) -> tuple[int, list[str], list[str]] | None:
    """The table row whose longest module name is a prefix of ``module`` (``cst_torchrl.`` dropped)."""
    rel = module.removeprefix("cst_torchrl.")
    best = max(((len(n), r) for r in rows for n in r[1] if rel == n or rel.startswith(n + ".")),
               key=lambda t: t[0], default=None)
    return None if best is None else best[1]


def under(rel: str, names: list[str]) -> bool:
    return any(rel == n or rel.startswith(n + ".") for n in names)


def test_the_table_names_modules_that_exist_and_places_every_module():
    rows = layer_table()
    assert [r[0] for r in rows] == list(range(1, len(rows) + 1)), "levels are 1, 2, ... from the lowest"
    for _, mods, deps in rows:
        for n in mods + [d for d in deps if d != "envs"]:
            assert f"cst_torchrl.{n}" in MODULES, f"docs/architecture.md names cst_torchrl.{n}, which does not exist"
    unplaced = [m for m in MODULES if m != "cst_torchrl" and row_of(m, rows) is None]
    assert not unplaced, f"docs/architecture.md's layer table has no row for {unplaced}"
    assert not graph()["cst_torchrl"]  # the root package imports nothing


def test_no_import_from_a_lower_layer_to_a_higher_one():
    rows = layer_table()
    bad = []
    for m, deps in graph().items():
        if m == "cst_torchrl":
            continue
        level, _, listed = row_of(m, rows)
        for d in sorted(deps):
            d_level, d_mods, _ = row_of(d, rows)
            rel = d.removeprefix("cst_torchrl.")
            if d_level > level:
                bad.append(f"{m} (level {level}) imports {d} (level {d_level})")
            elif d_level < level and not under(rel, listed):
                bad.append(f"{m} imports {d}, which its row's 'imports from' does not list")
    assert not bad, "\n".join(bad)


def test_no_import_cycles():
    found = cycles()
    assert not found, f"import cycles: {found}"


def test_only_experiments_import_a_domain_and_envs_imports_no_cst_torchrl():
    domain = sorted(m for m, p in MODULES.items() if any(n == "envs" or n.startswith("envs.") for n in imported(p, m)))
    assert domain and all(m.startswith("cst_torchrl.experiments.") for m in domain), domain
    envs = module_files("envs")
    for m, p in envs.items():
        assert not any(n.startswith("cst_torchrl") for n in imported(p, m, envs)), f"{m} imports cst_torchrl"


def test_nothing_imports_the_cli():
    """The command dispatches to the experiments; the library, benchmarks and examples never import it."""
    files = [(m, p) for m, p in MODULES.items() if m != "cst_torchrl.cli"]
    files += [(p.stem, p) for d in ("benchmarks", "examples") for p in sorted((ROOT / d).rglob("*.py"))]
    users = [str(p.relative_to(ROOT)) for m, p in files if any(n.startswith("cst_torchrl.cli") for n in imported(p, m))]
    assert not users, f"import cst_torchrl.cli: {users}"
