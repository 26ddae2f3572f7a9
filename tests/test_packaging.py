"""constraints.txt (the exact versions CI and the README install) must agree with pyproject.toml's ranges: every
dependency pinned, each pin inside its range, one pin per package."""

from __future__ import annotations

import tomllib
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]


def pins() -> dict[str, str]:
    found: dict[str, str] = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#")[0].strip()
        if not line:
            continue
        name, _, version = line.partition("==")
        assert version, f"constraints.txt: {line!r} is not an exact pin"
        key = canonicalize_name(name)
        assert key not in found, f"constraints.txt pins {name} twice"
        found[key] = version
    return found


def test_every_dependency_is_pinned_inside_its_range():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    requirements = [Requirement(r) for r in project["dependencies"] + project["optional-dependencies"]["test"]]
    pinned = pins()
    for req in requirements:
        key = canonicalize_name(req.name)
        assert key in pinned, f"{req.name} is not pinned in constraints.txt"
        assert req.specifier.contains(pinned[key]), f"{req.name}=={pinned[key]} is outside pyproject's {req.specifier}"


def test_the_installed_versions_are_the_pinned_ones():
    """The environment the tests run in is the one constraints.txt describes (CI installs through it)."""
    from importlib.metadata import version

    pinned = pins()
    for name in ("jax", "jaxlib", "mujoco-mjx", "brax", "evosax", "ray", "pyarrow", "numpy"):
        assert version(name) == pinned[canonicalize_name(name)], name
