"""The codebase's shape, held where it can regress: small modules and functions, settings
objects instead of parameter piles, one definition of each metric and of the default
model's name, and tensors in the fit created on the fit's device."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "invrender"
MAX_FILE_LINES = 600
MAX_FUNCTION_LINES = 80
MAX_PARAMETERS = 8
#: Dr.Jit plugin classes are defined inside one builder function (their methods must close
#: over the Mitsuba module of the active variant).
LONG_FUNCTION_ALLOWED = {("data/mitsuba_plugins.py", "_build")}
CONSTRUCTORS = {"zeros", "ones", "full", "empty", "tensor", "arange", "eye", "linspace",
                "rand", "randn", "randint"}


def _sources() -> list[tuple[str, str, ast.Module]]:
    out = []
    for path in sorted(PACKAGE.rglob("*.py")):
        text = path.read_text()
        out.append((path.relative_to(PACKAGE).as_posix(), text, ast.parse(text)))
    return out


def _functions(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            yield node


def test_files_are_at_most_600_lines():
    long = {rel: text.count("\n") for rel, text, _ in _sources()
            if text.count("\n") > MAX_FILE_LINES}
    assert not long, f"modules over {MAX_FILE_LINES} lines: {long}"


def test_functions_are_at_most_80_lines():
    long = []
    for rel, _, tree in _sources():
        for fn in _functions(tree):
            n = fn.end_lineno - fn.lineno + 1
            if n > MAX_FUNCTION_LINES and (rel, fn.name) not in LONG_FUNCTION_ALLOWED:
                long.append(f"{rel}:{fn.name} ({n})")
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines: {long}"


def test_at_most_three_public_functions_take_more_than_8_parameters():
    wide = []
    for rel, _, tree in _sources():
        for fn in _functions(tree):
            if fn.name.startswith("_"):
                continue
            a = fn.args
            names = [x.arg for x in a.posonlyargs + a.args + a.kwonlyargs]
            names = [x for x in names if x not in ("self", "cls")]
            if len(names) > MAX_PARAMETERS:
                wide.append(f"{rel}:{fn.name} ({len(names)})")
    assert len(wide) <= 3, f"public functions with > {MAX_PARAMETERS} parameters: {wide}"


def test_one_definition_of_each_metric():
    for name in ("psnr", "angular_error_deg"):
        defs = [rel for rel, _, tree in _sources() for fn in _functions(tree)
                if fn.name == name]
        assert len(defs) == 1, f"def {name} in {defs}"


def test_the_default_model_is_named_in_few_places():
    count = sum(text.count('"lambert_ggx"') for _, text, _ in _sources())
    count += sum(p.read_text().count('"lambert_ggx"') for p in PACKAGE.rglob("*.glsl"))
    assert count <= 3, f'the literal "lambert_ggx" appears {count} times in invrender/'


def test_tensors_in_the_fit_are_created_on_a_device():
    missing = []
    for rel, _, tree in _sources():
        if not rel.startswith("fit/"):
            continue
        for node in ast.walk(tree):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                    and node.func.attr in CONSTRUCTORS
                    and isinstance(node.func.value, ast.Name) and node.func.value.id == "torch"
                    and not any(k.arg == "device" for k in node.keywords)):
                missing.append(f"{rel}:{node.lineno} torch.{node.func.attr}")
    assert not missing, f"tensor constructors without a device in fit/: {missing}"
