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
    for node in ast.walk(tree):  # import forestseg.x.y as name
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == package.name and alias.asname:
                    modules.add(alias.asname)
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in modules \
                and node.attr.startswith("_") and not node.attr.startswith("__"):
            yield node.lineno, f"{node.value.id}.{node.attr}"


def test_no_private_name_is_imported_across_modules():
    found = [f"{path.relative_to(PACKAGE)}:{line}: {text}"
             for path in sorted(PACKAGE.rglob("*.py")) for line, text in _private_imports(path)]
    assert not found, "private names used across modules:\n" + "\n".join(found)


def test_no_test_reaches_a_private_name():
    tests = Path(__file__).parent
    found = [f"{path.name}:{line}: {text}" for path in sorted(tests.glob("*.py")) for line, text in _private_imports(path)]
    assert not found, "tests that use private names of forestseg:\n" + "\n".join(found)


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


#: The layers of ARCHITECTURE.md, bottom first: a module may import from its own folder and the ones before it.
LAYERS = ("core", "io", "grid", "gis", "features", "preprocessing", "layers", "trees", "evaluation", "stages",
          "engine", "report", "products", "testing", "cli")


def _imported_folders(path: Path, package: Path = PACKAGE):
    """(line, folder) of every module of `package` that `path` imports: the first folder below the package
    (``"core"`` for ``from ..core.errors import X``), or ``""`` for the package itself."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            parts = (node.module or "").split(".") if node.module else []
            if node.level:
                base = path.parent.relative_to(package.parent).parts
                base = base[:len(base) - node.level + 1]
                target = (*base, *parts)
            elif parts[:1] == [package.name]:
                target = tuple(parts)
            else:
                continue
            if len(target) > 1:
                yield node.lineno, target[1]
            else:  # from the package itself: each name is a folder, or the package's own namespace
                for alias in node.names:
                    yield node.lineno, alias.name if (package / alias.name).is_dir() else ""
        elif isinstance(node, ast.Import):
            for alias in node.names:
                parts = alias.name.split(".")
                if parts[0] == package.name:
                    yield node.lineno, parts[1] if len(parts) > 1 else ""


def _upward_imports(package: Path = PACKAGE):
    rank = {name: i for i, name in enumerate(LAYERS)}
    for path in sorted(package.rglob("*.py")):
        parts = path.relative_to(package).parts
        if len(parts) == 1:  # the package's __init__ and __main__ sit above every layer
            continue
        here = parts[0]
        for line, folder in _imported_folders(path, package):
            if folder == "" or rank.get(folder, len(LAYERS)) > rank[here]:
                yield f"{path.relative_to(package)}:{line}: {here} imports {folder or package.name}"


def test_every_folder_is_a_layer():
    folders = sorted(p.name for p in PACKAGE.iterdir() if p.is_dir() and (p / "__init__.py").is_file())
    assert folders == sorted(LAYERS)
    loose = sorted(p.name for p in PACKAGE.glob("*.py") if p.name not in ("__init__.py", "__main__.py"))
    assert not loose, f"modules outside the layers: {loose}"


def test_imports_point_down_the_layers():
    found = list(_upward_imports())
    assert not found, "imports that point up the layers:\n" + "\n".join(found)


def test_the_layer_check_finds_an_upward_import(tmp_path):
    package = tmp_path / "forestseg"
    for folder in ("core", "io", "trees"):
        (package / folder).mkdir(parents=True)
        (package / folder / "__init__.py").write_text("")
    (package / "__init__.py").write_text("")
    (package / "io" / "files.py").write_text("from ..core import errors\nfrom . import files\n")
    (package / "core" / "cloud.py").write_text("from ..io.files import read\nfrom .. import trees\n"
                                               "import forestseg.trees.chm\nfrom .. import __version__\n")
    assert sorted(_upward_imports(package)) == [
        "core/cloud.py:1: core imports io", "core/cloud.py:2: core imports trees",
        "core/cloud.py:3: core imports trees", "core/cloud.py:4: core imports forestseg"]
