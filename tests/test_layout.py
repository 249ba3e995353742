"""The package layout of DESIGN §2: imports only point schemas <- pipeline <- light_model <- flows,
and library code has no command-line or orchestration side effects."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
ORDER = ["schemas", "pipeline", "light_model", "flows"]
LIBRARY = ("schemas", "pipeline", "light_model")


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


def test_no_reverse_imports():
    bad = []
    for i, pkg in enumerate(ORDER):
        for f in (ROOT / pkg).rglob("*.py"):
            for name in _imports(f) & set(ORDER[i + 1:]):
                bad.append(f"{f.relative_to(ROOT)} imports {name}")
    assert not bad, "reverse imports:\n" + "\n".join(bad)


def test_library_has_no_cli_prefect_or_print():
    bad = []
    for pkg in LIBRARY:
        for f in (ROOT / pkg).rglob("*.py"):
            tree = ast.parse(f.read_text())
            for name in _imports(f) & {"argparse", "prefect", "click"}:
                bad.append(f"{f.relative_to(ROOT)} imports {name}")
            for node in ast.walk(tree):
                if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "print":
                    bad.append(f"{f.relative_to(ROOT)}:{node.lineno} prints")
                if isinstance(node, ast.arguments):  # say=print: prints whenever the caller says nothing
                    for d in node.defaults + [d for d in node.kw_defaults if d is not None]:
                        if isinstance(d, ast.Name) and d.id == "print":
                            bad.append(f"{f.relative_to(ROOT)}:{d.lineno} defaults to print")
    assert not bad, "\n".join(bad)


def test_checker_sees_a_reverse_import(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("from flows.cli import main\nimport pipeline.objects\n")
    assert _imports(f) == {"flows", "pipeline"}
