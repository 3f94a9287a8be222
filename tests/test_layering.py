"""No module of odinseg imports from a layer above its own.

The layers, lowest first (a module may import its own layer and any layer before it)::

    errors      odinseg/errors.py       user-facing errors
    config      odinseg/config.py       typed YAML configs
    geometry    odinseg/geometry/       pure tensor functions (projection, kNN, normals, boxes, ...)
    data        odinseg/data/           scenes, label spaces, readers/writers, preparation
    model       odinseg/model/          ODIN, its presets, weight conversion and decoding
    evaluation  odinseg/evaluation/     benchmark metrics (no model)
    checkpoint  odinseg/checkpoint.py   checkpoint folders: resolve, build the model, write, convert
    train       odinseg/train/          the training loop, its data and validation
    inference   odinseg/inference/      Segmenter, streaming, outputs, viewer
    cli         odinseg/cli/            one module per command
    odinseg     odinseg/__init__.py, odinseg/__main__.py (the entry points)

``checkpoint`` sits above ``model`` (it builds models) and below ``train`` and ``inference``
(which read and write checkpoint folders). ``config`` and ``errors`` are below everything.
One exception: ``from odinseg import __version__`` (package metadata) is allowed everywhere.

Every import counts: module-level and function-local ``import`` / ``from ... import``
statements, and the lazy re-exports of packages (``_EXPORTS`` tables of module names).
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "odinseg"

LAYERS = ("errors", "config", "geometry", "data", "model", "evaluation", "checkpoint", "train", "inference",
          "cli", "odinseg")
RANK = {name: rank for rank, name in enumerate(LAYERS)}


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def layer_of(module: str) -> str:
    """The layer of a module name inside odinseg (``odinseg.data.scene`` -> "data")."""
    parts = module.split(".")
    if len(parts) == 1 or parts[1] == "__main__":
        return "odinseg"
    if parts[1] not in RANK:
        raise AssertionError(f"{module}: not in any layer; add its package to LAYERS in {__file__}")
    return parts[1]


def is_module(name: str) -> bool:
    path = PACKAGE.parent.joinpath(*name.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def imported_modules(path: Path) -> list[tuple[int, str, str]]:
    """(line, module imported, first name taken from it or "") of every odinseg import in a file."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = module_name(path) if path.name == "__init__.py" else module_name(path).rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name, "") for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: resolve against this module's package
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, *([base] if base else [])])
            for alias in node.names:
                child = f"{base}.{alias.name}"
                found.append((node.lineno, child if is_module(child) else base, alias.name))
        elif isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "_EXPORTS"
                                                  for t in node.targets):
            if isinstance(node.value, ast.Dict):
                found += [(node.lineno, value.value, "") for value in node.value.values
                          if isinstance(value, ast.Constant) and isinstance(value.value, str)
                          and value.value.startswith("odinseg.")]
    return [(line, name, taken) for line, name, taken in found if name.split(".")[0] == "odinseg"]


def upward_imports() -> list[str]:
    problems = []
    for path in sorted(PACKAGE.rglob("*.py")):
        source = module_name(path)
        for line, target, taken in imported_modules(path):
            if target == "odinseg" and taken == "__version__":
                continue
            if RANK[layer_of(target)] > RANK[layer_of(source)]:
                problems.append(f"{path.relative_to(PACKAGE.parent)}:{line}: {source} ({layer_of(source)}) "
                                f"imports {target} ({layer_of(target)})")
    return problems


def test_no_module_imports_from_a_layer_above():
    problems = upward_imports()
    assert not problems, "imports against the layering:\n" + "\n".join(problems)


def test_every_package_is_in_a_layer():
    for path in PACKAGE.iterdir():
        if path.suffix == ".py" or (path / "__init__.py").is_file():
            layer_of(module_name(path if path.suffix == ".py" else path / "__init__.py"))


def test_the_check_sees_function_local_and_relative_imports(tmp_path, monkeypatch):
    source = tmp_path / "odinseg" / "geometry" / "probe.py"
    source.parent.mkdir(parents=True)
    (tmp_path / "odinseg" / "__init__.py").write_text("")
    (tmp_path / "odinseg" / "geometry" / "__init__.py").write_text("")
    (tmp_path / "odinseg" / "model").mkdir()
    (tmp_path / "odinseg" / "model" / "__init__.py").write_text("")
    (tmp_path / "odinseg" / "model" / "odin.py").write_text("")
    source.write_text("def f():\n    from odinseg.model import odin\n    from ..model.odin import ODIN\n")
    monkeypatch.setattr(__import__(__name__), "PACKAGE", tmp_path / "odinseg")
    assert [name for _, name, _ in imported_modules(source)] == ["odinseg.model.odin", "odinseg.model.odin"]
    assert len(upward_imports()) == 2
