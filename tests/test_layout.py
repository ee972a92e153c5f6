"""The package's layout rules that a reader checks by eye, checked on the source."""
from __future__ import annotations

import ast
from pathlib import Path

import forestseg

PACKAGE = Path(forestseg.__file__).parent


def _private_imports(path: Path, package: Path = PACKAGE):
    """(line, text) of each private name that `path` takes from another module of `package`: ``from .m
    import _name`` or ``m._name`` on an imported module. Private modules (``_params``, ``_outputs``...) are
    the package's own and may be imported as modules."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    modules = set()  # names bound to the package's modules in this file
    for node in ast.walk(tree):
        if not isinstance(node, ast.ImportFrom):
            continue
        parts = (node.module or "").split(".") if node.module else []
        if node.level:
            folder = path.parent
            for _ in range(node.level - 1):
                folder = folder.parent
        elif parts[:1] == [package.name]:
            folder, parts = package, parts[1:]
        else:
            continue  # another package's names are its business
        folder = folder.joinpath(*parts)
        for alias in node.names:
            if (folder / f"{alias.name}.py").is_file() or (folder / alias.name / "__init__.py").is_file():
                modules.add(alias.asname or alias.name)
            elif alias.name.startswith("_") and not alias.name.startswith("__"):
                yield node.lineno, f"from {'.' * node.level}{node.module or ''} import {alias.name}"
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in modules \
                and node.attr.startswith("_") and not node.attr.startswith("__"):
            yield node.lineno, f"{node.value.id}.{node.attr}"


def test_no_private_name_is_imported_across_modules():
    found = [f"{path.relative_to(PACKAGE)}:{line}: {text}"
             for path in sorted(PACKAGE.rglob("*.py")) for line, text in _private_imports(path)]
    assert not found, "private names used across modules:\n" + "\n".join(found)


def test_the_check_finds_private_names(tmp_path):
    package = tmp_path / "pkg"
    package.mkdir()
    for name in ("__init__", "io", "_params", "b"):
        (package / f"{name}.py").write_text("")
    probe = package / "a.py"
    probe.write_text("from . import _params, io\nfrom .b import _hidden, public\nfrom pkg.b import _also\n"
                     "from numpy import _private\nio._secret\n_params.REQUIRED\nio.__name__\n")
    assert [t for _, t in _private_imports(probe, package)] == [
        "from .b import _hidden", "from pkg.b import _also", "io._secret"]
