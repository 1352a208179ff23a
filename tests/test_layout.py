"""The package layout: the public names the README shows import, and imports point down the pipeline's stages only."""

from __future__ import annotations

import ast
import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "seetrek_torch"

# the stages in the order data flows through them; a module imports from its own folder and from lower layers only
LAYERS = (
    ("errors", "config"),
    ("runtime",),
    ("video",),
    ("semantics", "geometry"),  # side by side: neither imports the other
    ("objects",),  # detections placed with the odometry's points
    ("encoding",),
    ("pipeline",),
    ("collate", "hf"),  # the torch and transformers deliveries; a collator may hand over to a processor
    ("distributed",),
    ("cli", "__init__"),
)
RANK = {name: rank for rank, names in enumerate(LAYERS) for name in names}
SAME_LAYER_ALLOWED = {RANK["errors"], RANK["collate"]}

PUBLIC = {
    "seetrek_torch": ["SeeTrek", "SeeTrekConfig", "PROFILES", "VideoAnalysis", "SeeTrekResult", "SeeTrekCollator",
                      "analyze_video", "SeeTrekError", "InputError", "VideoReadError", "DetectorError",
                      "DetectorMissingError", "ConfigError", "ItemError", "MissingDependencyError"],
    "seetrek_torch.hf": ["SeeTrekProcessor", "SeeTrekBatch", "build_messages", "preset_for_processor", "answer_labels"],
    "seetrek_torch.distributed": ["preprocess", "read_manifest", "read_records", "start_local_ray", "BatchSummary"],
}


def _readme_names() -> set[tuple[str, str]]:
    """(module, name) of every ``from seetrek_torch... import ...`` line and dotted ``seetrek_torch.x.y`` name."""
    text = (ROOT / "README.md").read_text()
    names = set()
    for module, imported in re.findall(r"^\s*from (seetrek_torch[\w.]*) import ([\w, ]+)$", text, re.M):
        names.update((module, name.strip()) for name in imported.split(","))
    for dotted in re.findall(r"`(seetrek_torch(?:\.\w+)+)(?:\(\))?`", text):
        module, _, name = dotted.rpartition(".")
        names.add((module, name))
    return names


def _resolve(module: str, name: str) -> object:
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError):
        return importlib.import_module(f"{module}.{name}")  # the name is a module itself


def test_every_name_the_readme_shows_imports():
    names = _readme_names()
    assert ("seetrek_torch", "SeeTrek") in names and ("seetrek_torch.hf", "SeeTrekProcessor") in names
    for module, name in sorted(names):
        assert _resolve(module, name) is not None, f"README shows {module}.{name}"


@pytest.mark.parametrize("module", sorted(PUBLIC))
def test_public_api_names(module):
    loaded = importlib.import_module(module)
    for name in PUBLIC[module]:
        assert name in loaded.__all__ and getattr(loaded, name) is not None, f"{module}.{name}"


def _imports(path: Path) -> list[tuple[str, list[str]]]:
    """The seetrek_torch-relative targets of the relative imports in ``path``, with the names each imports."""
    parts = path.relative_to(PACKAGE).with_suffix("").parts
    package = list(parts[:-1])
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = package[:len(package) - (node.level - 1)]
            if node.module:
                found.append((".".join(base + node.module.split(".")), [a.name for a in node.names]))
            else:
                found.extend((".".join(base + [a.name]), []) for a in node.names)
    return found


def test_imports_point_down_the_layers():
    wrong = []
    modules = sorted(PACKAGE.rglob("*.py"))
    assert len(modules) > 40
    for path in modules:
        top = path.relative_to(PACKAGE).parts[0].removesuffix(".py")
        for target, _ in _imports(path):
            target_top = target.split(".")[0] if target else "__init__"
            if top == "testing" or target_top == "testing":
                ok = top == "testing" and target_top in ("testing", "errors")
            else:
                ok = (target_top == top or RANK[target_top] < RANK[top]
                      or (RANK[target_top] == RANK[top] and RANK[top] in SAME_LAYER_ALLOWED))
            if not ok:
                wrong.append(f"{path.relative_to(ROOT)} imports {target}")
    assert not wrong, "\n".join(wrong)


def test_every_folder_and_module_says_what_it_holds():
    folders = [path for path in PACKAGE.iterdir() if path.is_dir() and not path.name.startswith(("_", "."))]
    assert {path.name for path in folders} >= {"runtime", "video", "semantics", "geometry", "objects", "encoding",
                                               "pipeline", "hf", "distributed", "testing"}
    for folder in folders:
        init = folder / "__init__.py"
        assert init.exists(), folder
        if folder.name not in RANK and folder.name != "testing":
            pytest.fail(f"{folder.name} has no layer in LAYERS")
    for path in PACKAGE.rglob("*.py"):
        assert ast.get_docstring(ast.parse(path.read_text())), f"{path.relative_to(ROOT)} has no docstring"
