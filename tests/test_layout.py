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


FRAME_NAMES = {"FRAME", "JOINTS", "BODY", "HAND", "HAND_ROT", "OBJECT", "OBJ_ROT6D", "OBJ_TRANS", "MODALITIES",
               "SEPARATE", "MERGED", "frame_features", "frame_parts", "feature_levels"}


def _frame_definitions(path: Path) -> set[str]:
    """The module-level names of the frame layout that ``path`` defines (assigns or def's)."""
    found = set()
    for node in ast.parse(path.read_text()).body:
        targets = node.targets if isinstance(node, ast.Assign) else [getattr(node, "target", None)]
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            found.add(node.name)
        for t in targets:
            for n in ast.walk(t) if t is not None else ():
                if isinstance(n, ast.Name):
                    found.add(n.id)
    return found & FRAME_NAMES


def test_the_frame_layout_has_one_home():
    """light_model/frame.py defines the 195-number frame; nothing else in light_model or flows does."""
    home = ROOT / "light_model" / "frame.py"
    assert _frame_definitions(home) == FRAME_NAMES
    bad = [f"{f.relative_to(ROOT)} defines {sorted(_frame_definitions(f))}"
           for pkg in ("light_model", "flows") for f in (ROOT / pkg).rglob("*.py") if f != home and _frame_definitions(f)]
    assert not bad, "\n".join(bad)


def test_frame_checker_sees_a_copy(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("FRAME = 195\nBODY, HAND = slice(0, 66), slice(66, 186)\ndef feature_levels(x):\n    return x\nOTHER = 1\n")
    assert _frame_definitions(f) == {"FRAME", "BODY", "HAND", "feature_levels"}
