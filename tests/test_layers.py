"""The layers of docs/architecture.md, checked against every import in the package (function-level too).

Data flows one way: image -> features -> observations -> model -> posterior -> decision ->
evaluation. Each module belongs to one layer; the rules below are the ones the architecture
states. A new module must be given a layer here (the first test fails until it is).
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "fabplace"

LAYERS = {
    "kernels": ["_kernels"],
    "base": ["config", "exceptions", "io", "posterior", "progress", "images", "validation", "params",
             "choices", "threads", "estimator", "cluster"],
    "observe": ["features", "vocabulary", "assignment", "descriptors", "binarize", "encoder", "presets", "batch_encoding"],
    "tree": ["chow_liu"],
    "maps": ["fabmap", "fabmap2", "fabmap_fast", "maps", "batch", "place_map", "sharded"],
    "data": ["datasets", "openfabmap_io", "training", "frame_sources", "frame_datasets"],
    "compact": ["clustering", "compact", "hierarchical"],
    "online": ["loop_closure", "geometry", "sequence", "fusion", "verification_store"],
    "evaluation": ["evaluation"],
    "service": ["service"],  # Face-level: above Evaluation and Online, beside the command line
    "face": ["cli", "__main__"],
}
# (importing layer, imported layer) pairs the architecture forbids
FORBIDDEN = [
    *[("kernels", layer) for layer in LAYERS if layer != "kernels"],
    *[("base", layer) for layer in LAYERS if layer not in ("base", "kernels")],
    ("maps", "observe"), ("tree", "maps"), ("observe", "maps"), ("maps", "online"),
    ("online", "evaluation"), ("compact", "evaluation"), ("data", "evaluation"),
    *[(layer, "face") for layer in LAYERS if layer != "face"],
    # the service may import every layer but the command line; nothing in the library imports it
    *[(layer, "service") for layer in LAYERS if layer not in ("service", "face")],
]


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _layer(module: str) -> str | None:
    top = module.split(".")[1] if "." in module else None
    for layer, tops in LAYERS.items():
        if top in tops:
            return layer
    return None


def _imports(path: Path, module: str) -> set[str]:
    is_pkg = path.name == "__init__.py"
    package = module.split(".") if is_pkg else module.split(".")[:-1]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            names = [target] if node.module else [f"{target}.{a.name}" for a in node.names]
            out.update(n for n in names if n.startswith("fabplace."))
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("fabplace."))
    return out


MODULES = sorted((p, _module_name(p)) for p in ROOT.rglob("*.py") if p.parent.name != "__pycache__")


def test_every_module_has_a_layer():
    unplaced = [m for p, m in MODULES if m != "fabplace" and _layer(m) is None]
    assert not unplaced, f"give these modules a layer in tests/test_layers.py: {unplaced}"


@pytest.mark.parametrize("path, module", [(p, m) for p, m in MODULES if m != "fabplace"], ids=lambda x: str(x))
def test_imports_keep_the_layer_rules(path, module):
    mine = _layer(module)
    bad = []
    for target in _imports(path, module):
        theirs = _layer(target)
        if theirs is not None and theirs != mine and (mine, theirs) in FORBIDDEN:
            bad.append(f"{module} ({mine}) imports {target} ({theirs})")
    assert not bad, "; ".join(bad)


def test_the_checker_sees_function_level_imports(tmp_path):
    """The rules would be empty words if imports inside functions were not seen."""
    f = tmp_path / "probe.py"
    f.write_text("def f():\n    from ..evaluation.run import evaluate_dataset\n    from . import localizer\n")
    assert _imports(f, "fabplace.hierarchical.probe") == {"fabplace.evaluation.run",
                                                         "fabplace.hierarchical.localizer"}
    assert ("compact", "evaluation") in FORBIDDEN and _layer("fabplace.evaluation.run") == "evaluation"
