"""docs/architecture.md's direction of imports, checked on the source: each part imports only the parts it may, and
only the service imports Ray."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "evoctl"
# part -> the parts it may import (docs/architecture.md). A part is a subpackage or a top-level module.
ALLOWED = {
    "config": set(),
    "envs": {"config"},
    "control": {"config", "envs"},
    "learn": {"config", "envs", "control"},
    "runtime": {"config", "envs", "control", "learn"},
    "io": {"config"},
    "rundir": {"config", "io", "learn", "runtime"},
    "training": {"config", "io", "learn", "runtime", "rundir"},
    "service": {"config", "learn", "runtime", "training"},
    "eval": {"config", "envs", "control", "learn", "runtime", "io", "rundir"},
    "cli": {"config", "envs", "learn", "runtime", "io", "rundir", "training", "service", "eval"},
}


def part_of(path: Path) -> str:
    rel = path.relative_to(PACKAGE)
    return rel.parts[0].removesuffix(".py")


def imports(path: Path) -> set[str]:
    """Top-level names imported by the module (`evoctl.x...` as `evoctl.x`), wherever in the file (lazy ones too)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            if node.module == "evoctl":
                out |= {f"evoctl.{alias.name}" for alias in node.names}
    return out


def modules():
    return [p for p in sorted(PACKAGE.rglob("*.py")) if part_of(p) not in ("__init__", "__main__")]


def test_each_part_imports_only_the_parts_below_it():
    wrong = []
    for path in modules():
        part = part_of(path)
        for name in imports(path):
            if name.startswith("evoctl."):
                used = name.split(".")[1]
                if used != part and used not in ALLOWED[part]:
                    wrong.append(f"{path.relative_to(PACKAGE)} imports {name}")
    assert not wrong, wrong
    assert {part_of(p) for p in modules()} == set(ALLOWED), "a part the docs do not describe"


def test_only_the_service_imports_ray():
    users = {str(p.relative_to(PACKAGE)) for p in modules() if any(n.split(".")[0] == "ray" for n in imports(p))}
    assert users and all(u.startswith("service/") for u in users), users


def test_every_name_table_follows_the_config():
    """The names are written once, in evoctl.config; the tables that give each name its behaviour cover exactly
    those names."""
    from evoctl import config
    from evoctl.control import lowlevel, methods
    from evoctl.envs import SUITE
    from evoctl.envs.reacher import Reacher1D, SafetyReacher

    assert tuple(lowlevel.VARIANTS) == config.VARIANTS
    assert set(methods.METHOD_LAWS) | {"evocontrol"} == set(config.METHODS)
    assert config.ENVS == (Reacher1D.name, SafetyReacher.name, *SUITE)
