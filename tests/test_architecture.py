"""The shape of the code, checked: no import loop, the PPO code in functions that fit on a
screen, no module over a few screens, the CLI's entry point light, and the run folder's file
names spelled in :mod:`vlmagent.rundir` only."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "vlmagent"
#: The run folder's names (:mod:`vlmagent.rundir`).
RUN_FILES = {"metrics.jsonl", "eval.jsonl", "heldout.json", "result.json", ".lock"}
RUN_FOLDERS = {"final", "checkpoints", "tensorboard", "config.json"}
#: Modules about Hugging Face model folders, whose own ``config.json`` is not a run's.
MODEL_FOLDER_MODULES = {"models/loading.py", "pretrain/train.py"}
MAX_PPO_FUNCTION_LINES = 80
MAX_MODULE_LINES = 500
#: Modules over MAX_MODULE_LINES today, each being split by someone right now. Take one off
#: when its split lands; never add one (split the module instead). ``testing/`` (the tiny
#: model builders) is exempt as a whole. None today.
LONG_MODULES_BEING_SPLIT: set[str] = set()


def _modules() -> dict[str, Path]:
    found = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        found[name] = path
    return found


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The vlmagent modules ``name`` imports anywhere in its file (functions too)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name in modules}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*up, base] if base else up)
            if base in modules:
                out.add(base)
            out |= {f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in modules}
    out.discard(name)
    return out


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_cycle_finder_finds_a_loop() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycles(graph) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_module_imports_one_that_imports_it_back() -> None:
    modules = _modules()
    graph = {name: _imports(name, path, modules) for name, path in modules.items()}
    # runs.py imports the trainer inside functions only: the graph must see those too.
    assert "vlmagent.ppo.trainer" in graph["vlmagent.runs"]
    assert _cycles(graph) == []


def test_the_ppo_package_imports_nothing_above_it() -> None:
    modules = _modules()
    above = {"vlmagent.runs", "vlmagent.cli", "vlmagent.grid", "vlmagent.compare",
             "vlmagent.viewer", "vlmagent.viewer_page", "vlmagent.viewer_steps",
             "vlmagent.heldout"}
    for name, path in modules.items():
        if name.startswith("vlmagent.ppo."):
            assert not _imports(name, path, modules) & above, name


def _docstrings(tree: ast.AST) -> set[int]:
    ids = set()
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(body, list):
            for stmt in body:  # module, class and function docstrings, attribute docstrings
                if isinstance(stmt, ast.Expr) and isinstance(stmt.value, ast.Constant):
                    ids.add(id(stmt.value))
    return ids


def test_no_ppo_function_is_longer_than_a_screen() -> None:
    long = []
    for path in sorted((PACKAGE / "ppo").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_PPO_FUNCTION_LINES:
                    long.append(f"{path.name}:{node.name} ({lines} lines)")
    assert long == []


def test_run_folder_names_are_spelled_in_rundir_only() -> None:
    spelled = []
    for path in sorted(PACKAGE.rglob("*.py")):
        where = str(path.relative_to(PACKAGE))
        if where == "rundir.py":
            continue
        tree = ast.parse(path.read_text())
        docs = _docstrings(tree)
        for node in ast.walk(tree):
            if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Div):
                right = node.right
                if (isinstance(right, ast.Constant) and right.value in RUN_FOLDERS | RUN_FILES
                        and not (right.value == "config.json" and where in MODEL_FOLDER_MODULES)):
                    spelled.append(f"{where}:{node.lineno} / {right.value!r}")
            elif (isinstance(node, ast.Constant) and node.value in RUN_FILES
                  and id(node) not in docs):
                spelled.append(f"{where}:{node.lineno} {node.value!r}")
    assert spelled == []


def test_no_module_is_longer_than_a_few_screens() -> None:
    assert "cli.py" not in LONG_MODULES_BEING_SPLIT
    long = []
    for path in sorted(PACKAGE.rglob("*.py")):
        where = path.relative_to(PACKAGE).as_posix()
        if where.startswith("testing/") or where in LONG_MODULES_BEING_SPLIT:
            continue
        lines = len(path.read_text().splitlines())
        if lines > MAX_MODULE_LINES:
            long.append(f"{where} ({lines} lines)")
    assert long == []


def test_the_cli_entry_point_imports_nothing_heavy() -> None:
    # main() installs the signal handling of vlmagent.ppo.runio before every command,
    # --help included: that module must stay light to import.
    code = (
        "import sys, vlmagent.cli, vlmagent.ppo.runio; "
        "print([m for m in ('torch', 'transformers', 'peft', 'bitsandbytes', 'rich.console') "
        "if m in sys.modules])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
